"""A trained checkpoint as a served policy: the observation it accepts, validation, batched inference.

One request is a dict of numpy arrays and a prompt (the keys below); the answer is the whole
predicted action chunk ``f32[action_horizon, action_dim]`` in the robot's units (unnormalized with
the checkpoint's statistics). Inference runs exactly the evaluator's path
(``evaluation.rollout.rig_to_model_observation`` -> KV-cached DDIM -> unnormalize), so a served
policy acts as the fused evaluator's does.

Observation keys (``A`` arms; shapes per request, no batch axis):

=============================  ==================  ==============================================
key                            shape / dtype       when
=============================  ==================  ==============================================
``observation/image``          u8[H, W, 3]         policies that see the image (any H, W; resized)
``observation/point_cloud``    f32[N, 3]           policies that see the point cloud (world frame,
                                                   any N; FPS to the model's count)
``observation/tactile``        f32[A, 12]          policies that feel (the rig's tactile layout)
``observation/state``          f32[7 A]            always (per arm: xyz, Euler xyz, gripper)
``observation/object_pose``    f32[7 O]            privileged checkpoints (object xyz + quaternion)
``observation/fingertip_pos``  f32[A, 3]           policies that embed the point tokens relative to
                                                   the hand (``point_position_embedding='hand'``;
                                                   world-frame midpoint of each arm's pads)
``prompt``                     str                 always (the instruction)
``observation/num_valid_points``  int              optional: real points before padding (default N)
``observation/wrist_image``    u8[H, W, 3]         wrist-camera policies (any H, W; resized); others
                                                   accept and ignore it (LIBERO-style clients)
=============================  ==================  ==============================================

Arrays of another float dtype are cast to f32; wrong shapes, non-finite values, missing keys and
unknown keys (other than ``observation/wrist_image``) raise :class:`RequestError` naming the key.
"""
from __future__ import annotations

import dataclasses
import pathlib
import threading
import time
from typing import Any, Mapping, Optional, Sequence

import jax
import numpy as np

from mla_jax.errors import UserError
from mla_jax.evaluation.rollout import policy_actions
from mla_jax.model.policy import MLAPolicy, check_noise_scale
from mla_jax.sim.env import RigObservation
from mla_jax.types import STATE_DIM_PER_ARM, TACTILE_DIM_PER_ARM

IGNORED_KEYS = ("observation/wrist_image",)
OPTIONAL_KEYS = ("observation/num_valid_points",)
# the rig's control rate: one action per 100 ms control step (sim.env)
CONTROL_HZ = 10.0


class RequestError(UserError, ValueError):
    """A request the policy cannot run; the message names the key and what was expected."""


@dataclasses.dataclass(frozen=True)
class FieldSpec:
    """One observation key: its shape (None: any length) and dtype kind ('u8', 'f', 'i', 'str')."""

    key: str
    shape: tuple
    dtype: str

    def describe(self) -> dict:
        return {"shape": [(-1 if d is None else d) for d in self.shape], "dtype": self.dtype}


def _bucket_sizes(max_batch: int) -> tuple[int, ...]:
    sizes, b = [], 1
    while b < max_batch:
        sizes.append(b)
        b *= 2
    return tuple(sizes + [max_batch])


class ServedPolicy:
    """A checkpoint loaded once, with jitted batched inference compiled per (batch bucket, shapes).

    ``infer(requests)`` takes validated requests (see :meth:`validate`) and returns one action chunk
    per request. Batches are padded to a power of two up to ``max_batch`` so that few programs are
    compiled; :meth:`warm_up` compiles them for the default shapes before serving.
    """

    def __init__(self, checkpoint, *, dataset: str = "", max_batch: int = 8, num_steps: Optional[int] = None,
                 seed: int = 0, ema: bool = True, noise_scale: Optional[float] = None):
        from mla_jax.evaluation.bundle import load_policy_bundle

        self.checkpoint = pathlib.Path(checkpoint)
        self.bundle = load_policy_bundle(checkpoint, dataset=dataset, ema=ema)
        self.num_steps = int(num_steps or self.config.num_ddim_steps)
        # the initial diffusion noise's scale (model.policy.sample_actions); default: the checkpoint's
        self.noise_scale = self.bundle.noise_scale if noise_scale is None else float(noise_scale)
        check_noise_scale(self.noise_scale)  # at start-up, not at the first request's trace
        self.max_batch = int(max_batch)
        if self.max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        self.buckets = _bucket_sizes(self.max_batch)
        self._model = MLAPolicy(self.config)
        self._infer = jax.jit(self._infer_batch)
        self._key = jax.random.key(seed)
        self._key_lock = threading.Lock()
        self.specs = self._field_specs()

    @property
    def config(self):
        return self.bundle.config

    @property
    def inputs(self) -> tuple:
        return self.bundle.used_inputs

    # -- what the policy expects ---------------------------------------------------------------

    def _field_specs(self) -> dict[str, FieldSpec]:
        cfg, a = self.config, self.config.num_arms
        used = set(self.inputs) & set(cfg.modalities)
        specs = {"observation/state": FieldSpec("observation/state", (STATE_DIM_PER_ARM * a,), "f"),
                 "prompt": FieldSpec("prompt", (), "str")}
        if "image" in used:
            specs["observation/image"] = FieldSpec("observation/image", (None, None, 3), "u8")
        if "wrist_image" in used:
            specs["observation/wrist_image"] = FieldSpec("observation/wrist_image", (None, None, 3), "u8")
        if "point_cloud" in used:
            specs["observation/point_cloud"] = FieldSpec("observation/point_cloud", (None, 3), "f")
            if cfg.point_position_embedding == "hand":
                specs["observation/fingertip_pos"] = FieldSpec("observation/fingertip_pos", (a, 3), "f")
        if "tactile" in used:
            specs["observation/tactile"] = FieldSpec("observation/tactile", (a, TACTILE_DIM_PER_ARM), "f")
        if self.bundle.privileged_state:
            objects = cfg.state_dim - STATE_DIM_PER_ARM * a
            specs["observation/object_pose"] = FieldSpec("observation/object_pose", (objects,), "f")
        return specs

    def metadata(self) -> dict:
        """What a client needs to know; sent on connect."""
        return {
            "policy": "mla_jax",
            "checkpoint": str(self.checkpoint),
            "dataset": self.bundle.dataset,
            "inputs": list(self.inputs),
            "observation": {k: s.describe() for k, s in self.specs.items()},
            "optional": list(OPTIONAL_KEYS),
            "ignored": [k for k in IGNORED_KEYS if k not in self.specs],
            "action": {"shape": [self.config.action_horizon, self.config.action_dim], "dtype": "float32",
                       "layout": "per arm: end-effector delta xyz (m), delta Euler xyz (rad), gripper "
                                 "(1 closed, 0 open); one action per control step",
                       "execute_steps": self.bundle.execute_steps},
            "action_horizon": self.config.action_horizon,
            "control_hz": CONTROL_HZ,
            "num_arms": self.config.num_arms,
            "max_batch": self.max_batch,
        }

    def validate(self, request: Mapping[str, Any]) -> dict:
        """A request dict -> its arrays as f32/u8 numpy and the prompt; raises :class:`RequestError`."""
        if not isinstance(request, Mapping):
            raise RequestError(f"a request must be a map of observation keys, got {type(request).__name__}")
        unknown = sorted(set(request) - set(self.specs) - set(OPTIONAL_KEYS) - set(IGNORED_KEYS))
        if unknown:
            raise RequestError(f"unknown key(s) {unknown}; this policy reads {sorted(self.specs)}")
        missing = sorted(set(self.specs) - set(request))
        if missing:
            raise RequestError(f"missing key(s) {missing}; this policy reads {sorted(self.specs)}")
        out = {}
        for key, spec in self.specs.items():
            value = request[key]
            if spec.dtype == "str":
                if not isinstance(value, str) or not value.strip():
                    raise RequestError(f"{key}: expected a non-empty string, got {type(value).__name__}")
                out[key] = value
                continue
            value = np.asarray(value)
            if value.ndim != len(spec.shape) or any(w is not None and w != g for w, g in zip(spec.shape, value.shape)):
                raise RequestError(f"{key}: expected shape {spec.describe()['shape']} (-1: any), found "
                                   f"{list(value.shape)}")
            if spec.dtype == "u8":
                if value.dtype != np.uint8:
                    raise RequestError(f"{key}: expected dtype uint8, found {value.dtype}")
            else:
                if not (np.issubdtype(value.dtype, np.floating) or np.issubdtype(value.dtype, np.integer)):
                    raise RequestError(f"{key}: expected a float dtype, found {value.dtype}")
                value = value.astype(np.float32)
                if not np.isfinite(value).all():
                    raise RequestError(f"{key}: contains NaN or inf")
            if 0 in value.shape:
                raise RequestError(f"{key}: is empty (shape {list(value.shape)})")
            out[key] = value
        n = out["observation/point_cloud"].shape[0] if "observation/point_cloud" in out else 1
        valid = request.get("observation/num_valid_points", n)
        if np.ndim(valid) != 0 or not 0 <= int(valid) <= n:
            raise RequestError(f"observation/num_valid_points: expected an int in [0, {n}], got {valid!r}")
        out["observation/num_valid_points"] = int(valid)
        return out

    # -- inference -----------------------------------------------------------------------------

    def _infer_batch(self, params, rig: RigObservation, tokens, mask, key):
        return policy_actions(self._model, self.bundle, params, rig, tokens, mask, key, self.num_steps,
                              self.noise_scale)

    def _stack(self, requests: Sequence[dict], size: int) -> tuple[RigObservation, np.ndarray, np.ndarray]:
        padded = list(requests) + [requests[-1]] * (size - len(requests))
        a = self.config.num_arms

        def field(key, default_shape, dtype=np.float32):
            if key in self.specs:
                return np.stack([r[key] for r in padded])
            return np.zeros((size,) + default_shape, dtype)

        image = field("observation/image", (self.config.image_size, self.config.image_size, 3), np.uint8)
        cloud = field("observation/point_cloud", (self.config.num_points, 3))
        objects = field("observation/object_pose", (0,))
        rig = RigObservation(
            image=image, wrist_image=field("observation/wrist_image", (1, 1, 3), np.uint8), depth=np.zeros((size, 1, 1), np.float32),
            point_cloud=cloud, num_valid_points=np.array([r["observation/num_valid_points"] for r in padded], np.int32),
            tactile=field("observation/tactile", (a, TACTILE_DIM_PER_ARM)), state=field("observation/state", ()),
            joint_pos=np.zeros((size, 1), np.float32), joint_vel=np.zeros((size, 1), np.float32),
            fingertip_pos=field("observation/fingertip_pos", (a, 3)),
            intrinsics=np.broadcast_to(np.eye(3, dtype=np.float32), (size, 3, 3)),
            extrinsics=np.broadcast_to(np.eye(4, dtype=np.float32), (size, 4, 4)),
            object_pose=objects)
        tokens, mask = self.bundle.tokenizer.batch_encode([r["prompt"] for r in padded], self.config.max_text_len,
                                                   truncate=True)
        return rig, np.asarray(tokens, np.int32), np.asarray(mask, bool)

    def _next_key(self) -> jax.Array:
        with self._key_lock:
            self._key, key = jax.random.split(self._key)
        return key

    def infer(self, requests: Sequence[dict]) -> np.ndarray:
        """Validated requests (all with the same image / point-cloud shapes) -> f32[len, H, D]."""
        if not requests:
            raise ValueError("infer needs at least one request")
        out = []
        for start in range(0, len(requests), self.max_batch):
            chunk = requests[start:start + self.max_batch]
            size = next(b for b in self.buckets if b >= len(chunk))
            rig, tokens, mask = self._stack(chunk, size)
            actions = self._infer(self.bundle.params, rig, tokens, mask, self._next_key())
            out.append(np.asarray(actions, np.float32)[: len(chunk)])
        return np.concatenate(out)

    def example_request(self, seed: int = 0) -> dict:
        """A valid request of the default shapes (random values), for warm-up, tests and benchmarks."""
        rng = np.random.default_rng(seed)
        cfg, request = self.config, {}
        for key, spec in self.specs.items():
            if spec.dtype == "str":
                request[key] = "press the stamp onto the paper"
            elif key in ("observation/image", "observation/wrist_image"):
                request[key] = rng.integers(0, 256, (cfg.image_size, cfg.image_size, 3), dtype=np.uint8)
            elif key == "observation/point_cloud":
                request[key] = rng.uniform(-0.3, 0.3, (cfg.num_points, 3)).astype(np.float32)
            else:
                request[key] = rng.normal(scale=0.05, size=spec.shape).astype(np.float32)
        return request

    def warm_up(self) -> float:
        """Compiles every batch bucket for the default shapes; returns the seconds it took."""
        start = time.perf_counter()
        request = self.validate(self.example_request())
        for size in self.buckets:
            self.infer([request] * size)
        return time.perf_counter() - start


def shape_key(request: dict) -> tuple:
    """Requests with equal keys can share one batch (same compiled program)."""
    return tuple(np.shape(request[k]) for k in ("observation/image", "observation/wrist_image",
                                                "observation/point_cloud") if k in request)
