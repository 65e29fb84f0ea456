"""The one observation/batch schema shared by the data pipeline, the rig and the model.

Conventions (every producer and consumer follows these):

* Arrays carry a leading batch axis ``B``. ``A`` is the number of arms (1 or 2).
* ``image`` is RGB float32 in [0, 1], shape ``[B, H, W, 3]`` (the model's main camera).
* ``wrist_image`` is the camera on arm 0's hand, as ``image`` (``[B, H, W, 3]`` at the model's
  ``image_size``), for policies whose ``modalities`` list ``'wrist_image'``; a batch for a
  policy without it may carry a ``[B, 1, 1, 3]`` zero placeholder (always absent).
* ``point_cloud`` is float32 ``[B, N, 3]`` in the world frame, metres (N = 1024 by default).
* ``tactile`` is float32 ``[B, A, 12]``: per arm two fingertip sensors (left pad, then right
  pad), 6 values each, layout ``[F_n, F_t, cos(theta), sin(theta), F_t1, F_t2]`` in newtons
  (see ``mla_jax.sim.tactile`` for the frame); the model sees it already scaled.
* ``state`` is float32 ``[B, S]``: per arm end-effector xyz (3), Euler rpy (3), gripper (1),
  normalized by the dataset statistics (gripper untouched); arms concatenated.
* ``text_tokens`` int32 ``[B, L]`` with ``text_mask`` bool ``[B, L]`` (True = real token),
  right-padded, BOS not included (the policy adds it).
* Cameras use the OpenCV pinhole convention: ``intrinsics`` ``[B, 3, 3]`` maps camera-frame
  points (x right, y down, z forward) to pixels ``(u, v)`` with ``u`` along the image width
  (column) and ``v`` along the height (row); ``extrinsics`` ``[B, 4, 4]`` is world -> camera.
  Intrinsics are for the resolution of ``image`` as stored in the batch.
* ``fingertip_pos`` float32 ``[B, A, 3]`` world-frame midpoint of each arm's two pads, used for
  the tactile-image / tactile-point-cloud contrastive positives.
* ``*_present`` bool ``[B]`` says whether a modality exists for a sample; when False its
  values are zeros and the model uses zero tokens with a mask (the paper's reserved tokens).

Actions are ``[B, H, D]`` with D = 7 per arm (delta xyz, delta Euler rpy, gripper in [0, 1]),
normalized to [-1, 1] by q01/q99 bounds (gripper untouched), ``action_mask`` ``[B, H]`` False
past an episode's end.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

ACTION_DIM_PER_ARM = 7
STATE_DIM_PER_ARM = 7
TACTILE_DIM_PER_ARM = 12


# ----------------------------------------------------------------------------------- modalities

def _state_dim(dims) -> int:
    return getattr(dims, "state_dim", None) or STATE_DIM_PER_ARM * dims.num_arms


@dataclasses.dataclass(frozen=True)
class ModalitySpec:
    """One observation input the policy can tokenize, declared once.

    ``name`` is the ``Observation`` field its tokenizer reads and the name ``config.modalities``
    and ``config.inputs`` use; ``flag`` its presence field. ``sample_shape(dims)`` is one sample's
    shape from the model's dimensions (anything with ``image_size``, ``num_points``, ``num_arms``
    and optionally ``state_dim``: an ``MLAConfig`` or the pipeline's ``SampleOptions``);
    ``num_tokens(config)`` its token count in an ``MLAConfig``; ``after_text`` places its tokens
    after the instruction (the state token) instead of before it; ``random(rng, shape)`` draws
    plausible values (benchmarks, tests). The token layout, the observation checks, the dummy,
    random and empty observations, the presence flags and the pipeline's sample shapes all derive
    from :data:`MODALITY_SPECS`: a new modality is a spec here, an ``Observation`` field pair and
    its tokenizer (``mla_jax.model.policy``).
    """

    name: str
    sample_shape: Callable[[Any], tuple]
    num_tokens: Callable[[Any], int]
    random: Callable[[np.random.Generator, tuple], np.ndarray]
    after_text: bool = False

    @property
    def flag(self) -> str:
        return f"{self.name}_present"


def _image_shape(dims) -> tuple:
    return (dims.image_size, dims.image_size, 3)


def _patches(config) -> int:
    return (config.image_size // config.patch_size) ** 2


# In sequence order (the ones before the instruction first).
MODALITY_SPECS = (
    ModalitySpec("point_cloud", lambda d: (d.num_points, 3), lambda c: c.point_stages[-1][0],
                 lambda rng, shape: rng.uniform(-0.5, 0.5, shape)),
    ModalitySpec("image", _image_shape, _patches, lambda rng, shape: rng.uniform(0.0, 1.0, shape)),
    # The camera on arm 0's hand: the main camera's size and patches, its own tokenizer.
    ModalitySpec("wrist_image", _image_shape, _patches, lambda rng, shape: rng.uniform(0.0, 1.0, shape)),
    ModalitySpec("tactile", lambda d: (d.num_arms, TACTILE_DIM_PER_ARM), lambda c: c.num_arms,
                 lambda rng, shape: rng.normal(size=shape)),
    ModalitySpec("state", lambda d: (_state_dim(d),), lambda c: 1, lambda rng, shape: rng.uniform(-1.0, 1.0, shape),
                 after_text=True),
)
MODALITY = {spec.name: spec for spec in MODALITY_SPECS}


@flax.struct.dataclass
class Observation:
    image: jax.Array  # f32[B, H, W, 3] in [0, 1]
    wrist_image: jax.Array  # f32[B, H, W, 3] in [0, 1] (or the [B, 1, 1, 3] absent placeholder)
    point_cloud: jax.Array  # f32[B, N, 3] world frame
    tactile: jax.Array  # f32[B, A, 12]
    state: jax.Array  # f32[B, S]
    text_tokens: jax.Array  # i32[B, L]
    text_mask: jax.Array  # bool[B, L]
    intrinsics: jax.Array  # f32[B, 3, 3]
    extrinsics: jax.Array  # f32[B, 4, 4] world -> camera
    fingertip_pos: jax.Array  # f32[B, A, 3]
    image_present: jax.Array  # bool[B]
    wrist_image_present: jax.Array  # bool[B]
    point_cloud_present: jax.Array  # bool[B]
    tactile_present: jax.Array  # bool[B]
    state_present: jax.Array  # bool[B]

    @property
    def batch_size(self) -> int:
        return self.image.shape[0]

    def keep_only(self, inputs) -> "Observation":
        """This observation with the modalities not named in ``inputs`` marked absent (zeros and
        mask: the paper's reserved tokens). How a training stage withholds an input, and how the
        evaluator withholds the same one from a policy trained without it."""
        changes = {}
        for name in MODALITY_FLAGS:
            if name not in inputs:
                changes[name] = jnp.zeros_like(getattr(self, name))
                changes[MODALITY_FLAGS[name]] = jnp.zeros_like(getattr(self, MODALITY_FLAGS[name]))
        return self.replace(**changes) if changes else self


# observation field -> its presence flag
MODALITY_FLAGS = {spec.name: spec.flag for spec in MODALITY_SPECS}


@flax.struct.dataclass
class FutureTargets:
    """The next keyframe's observation, for the post-training future-prediction losses."""

    image: jax.Array  # f32[B, H, W, 3] in [0, 1]
    foreground: jax.Array  # bool[B, H, W] (all True where depth is absent)
    point_cloud: jax.Array  # f32[B, N, 3]
    tactile: jax.Array  # f32[B, A, 12]
    present: jax.Array  # bool[B]


@flax.struct.dataclass
class Batch:
    observation: Observation
    actions: jax.Array  # f32[B, H, D] normalized
    action_mask: jax.Array  # bool[B, H]
    future: Optional[FutureTargets] = None
    # f32[B, O, 3]: the task objects' positions, normalized as the state's end-effector xyz (see
    # ``mla_jax.data.samples``); only for the auxiliary object-position loss (training only)
    object_position: Optional[jax.Array] = None


def empty_observation(
    batch_size: int,
    *,
    image_size: int = 224,
    num_points: int = 1024,
    num_arms: int = 1,
    state_dim: int = STATE_DIM_PER_ARM,
    text_len: int = 32,
) -> Observation:
    """An all-absent observation of the given shapes (zeros, every ``*_present`` False)."""
    dims = _Dims(image_size, num_points, num_arms, state_dim)
    return observation_of(dims, batch_size, text_len, present=False)


@dataclasses.dataclass(frozen=True)
class _Dims:
    image_size: int
    num_points: int
    num_arms: int
    state_dim: int


def observation_of(dims, batch_size: int, text_len: int, *, present: bool,
                   rng: Optional[np.random.Generator] = None) -> Observation:
    """An observation of ``dims``' shapes (see :class:`ModalitySpec`): every modality zeros (or
    ``spec.random`` values with ``rng``) and flagged ``present``; text ids 0 with the mask equal
    to ``present``; identity intrinsics and extrinsics; fingertips at the origin."""
    b = batch_size
    fields = {}
    for spec in MODALITY_SPECS:
        shape = (b,) + tuple(spec.sample_shape(dims))
        value = np.zeros(shape) if rng is None else spec.random(rng, shape)
        fields[spec.name] = jnp.asarray(value, jnp.float32)
        fields[spec.flag] = jnp.full((b,), present, bool)
    return Observation(
        **fields,
        text_tokens=jnp.zeros((b, text_len), jnp.int32),
        text_mask=jnp.full((b, text_len), present, bool),
        intrinsics=jnp.broadcast_to(jnp.eye(3, dtype=jnp.float32), (b, 3, 3)),
        extrinsics=jnp.broadcast_to(jnp.eye(4, dtype=jnp.float32), (b, 4, 4)),
        fingertip_pos=jnp.zeros((b, dims.num_arms, 3), jnp.float32),
    )
