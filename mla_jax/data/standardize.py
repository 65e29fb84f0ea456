"""Per-dataset key mapping: a raw RLDS episode (numpy, steps stacked) -> ``Episode``.

One function per dataset kind (``standardize_rig``, ``standardize_bridge``, ``standardize_oxe``),
chosen by ``registry.get_spec(name).kind``. Every missing key, wrong shape or non-finite value
raises ``DataError`` naming the dataset, the episode, the first offending step and the key.

A raw episode is the dict the reader makes: ``steps`` (the step features stacked along a
leading T axis), ``episode_metadata`` and ``episode_id`` (str). TFDS stores an episode's steps
stacked, so a wrong shape is one of the whole episode (reported at step 0); non-finite values
are reported at the first step that has one.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from mla_jax.data.errors import DataError
from mla_jax.data.registry import DatasetSpec, get_spec
from mla_jax.types import ACTION_DIM_PER_ARM, STATE_DIM_PER_ARM, TACTILE_DIM_PER_ARM

RIG_JOINTS_PER_ARM = 9  # 7 arm joints + 2 finger joints
RIG_ARM_JOINTS = 7


@dataclasses.dataclass
class Episode:
    """One episode in our schema (numpy, T frames; None = the dataset lacks it).

    image: u8[T, H, W, 3]; depth: f32[T, H, W]; point_cloud: f32[T, N, 3] world frame;
    tactile: f32[T, A, 12]; state: f32[T, A*7]; action: f32[T, A*7] recorded per step;
    joint_vel: f32[T, J] arm joints (the keyframe 'stopped' rule); gripper: f32[T, A] the
    gripper signal for keyframes and keyframe-action targets; fingertip_pos: f32[T, A, 3];
    intrinsics: f32[T, 3, 3]; extrinsics: f32[T, 4, 4] world -> camera; object_pose: f32[T, O*7]
    the rig's privileged object poses (xyz + quaternion each); wrist_image: u8[T, H', W', 3] the
    camera on arm 0's hand (read only for a policy that uses it).
    """

    dataset: str
    episode_id: str
    instruction: str
    num_arms: int
    image: Optional[np.ndarray]
    state: Optional[np.ndarray]
    action: Optional[np.ndarray]
    gripper: np.ndarray
    depth: Optional[np.ndarray] = None
    point_cloud: Optional[np.ndarray] = None
    tactile: Optional[np.ndarray] = None
    joint_vel: Optional[np.ndarray] = None
    fingertip_pos: Optional[np.ndarray] = None
    intrinsics: Optional[np.ndarray] = None
    extrinsics: Optional[np.ndarray] = None
    object_pose: Optional[np.ndarray] = None
    wrist_image: Optional[np.ndarray] = None

    @property
    def length(self) -> int:
        return int(self.gripper.shape[0])


class _Reader:
    """Key lookup and validation with the error location filled in."""

    def __init__(self, raw: Mapping[str, Any], dataset: str):
        self.dataset = dataset
        self.episode = str(raw.get("episode_id", "?"))
        self.steps = raw.get("steps")
        self.meta = raw.get("episode_metadata") or {}
        if not isinstance(self.steps, Mapping):
            raise self.error("episode has no 'steps'", key="steps")
        self.length = _first_length(self.steps)
        if self.length == 0:
            raise self.error("episode has no steps", key="steps")

    def error(self, message: str, *, step: Optional[int] = None, key: Optional[str] = None) -> DataError:
        return DataError(message, dataset=self.dataset, episode=self.episode, step=step, key=key)

    def has(self, key: str) -> bool:
        return _lookup(self.steps, key) is not None

    def get(self, key: str, trailing: Optional[Sequence[Optional[int]]] = None, *, dtype=None,
            finite: bool = False) -> np.ndarray:
        """The stacked values of step key 'a/b', checked against ``trailing`` (None dims free)."""
        value = _lookup(self.steps, key)
        if value is None:
            raise self.error(f"missing key (absent from every step; has {_keys(self.steps)})", step=0, key=key)
        value = np.asarray(value)
        if value.shape[:1] != (self.length,):
            raise self.error(f"expected {self.length} steps, got array of shape {value.shape}", step=0, key=key)
        if trailing is not None:
            self._check_shape(key, value, tuple(trailing))
        if dtype is not None:
            value = value.astype(dtype)
        if finite and value.dtype.kind == "f":
            bad = ~np.isfinite(value.reshape(self.length, -1)).all(axis=1)
            if bad.any():
                raise self.error("non-finite value", step=int(np.argmax(bad)), key=key)
        return value

    def _check_shape(self, key: str, value: np.ndarray, trailing: tuple) -> None:
        def ok(shape) -> bool:
            return len(shape) == len(trailing) and all(t is None or s == t for s, t in zip(shape, trailing))

        if not ok(value.shape[1:]):
            raise self.error(f"shape {value.shape[1:]} != expected {_fmt(trailing)}", step=0, key=key)

    def instruction(self, key: str, fallback_meta: Optional[str] = None) -> str:
        value = _lookup(self.steps, key)
        if value is None and fallback_meta is not None and fallback_meta in self.meta:
            return _decode_text(np.asarray(self.meta[fallback_meta]))
        if value is None:
            raise self.error("missing language instruction", step=0, key=key)
        return _decode_text(np.asarray(value)[0])

    def meta_int(self, key: str, default: Optional[int] = None) -> int:
        if key not in self.meta:
            if default is None:
                raise self.error("missing episode metadata", key=f"episode_metadata/{key}")
            return default
        return int(np.asarray(self.meta[key]))


def standardize(raw: Mapping[str, Any], dataset: str, spec: Optional[DatasetSpec] = None) -> Episode:
    """Dispatches to the standardize function of the dataset's kind."""
    spec = spec or get_spec(dataset)
    fn = _KINDS.get(spec.kind)
    if fn is None:
        raise DataError(f"no standardize function for kind {spec.kind!r}", dataset=dataset)
    return fn(raw, spec)


def standardize_rig(raw: Mapping[str, Any], spec: DatasetSpec) -> Episode:
    """Our MJX rig's schema (see the module docstring of mla_jax.sim.rlds_writer)."""
    r = _Reader(raw, spec.name)
    arms = r.meta_int("num_arms", default=None)
    if arms not in (1, 2):
        raise r.error(f"num_arms must be 1 or 2, got {arms}", key="episode_metadata/num_arms")
    image = r.get("observation/image", (None, None, 3), dtype=np.uint8)
    h, w = image.shape[1:3]
    state = r.get("observation/state", (arms * STATE_DIM_PER_ARM,), dtype=np.float32, finite=True)
    action = r.get("action", (arms * ACTION_DIM_PER_ARM,), dtype=np.float32, finite=True)
    joint_vel = r.get("observation/joint_vel", (arms * RIG_JOINTS_PER_ARM,), dtype=np.float32, finite=True)
    joint_vel = joint_vel.reshape(r.length, arms, RIG_JOINTS_PER_ARM)[:, :, :RIG_ARM_JOINTS].reshape(r.length, -1)
    return Episode(
        dataset=spec.name,
        episode_id=r.episode,
        instruction=r.instruction("language_instruction", fallback_meta="task"),
        num_arms=arms,
        image=image,
        depth=r.get("observation/depth", (h, w), dtype=np.float32, finite=True),
        point_cloud=r.get("observation/point_cloud", (None, 3), dtype=np.float32, finite=True),
        tactile=r.get("observation/tactile", (arms, TACTILE_DIM_PER_ARM), dtype=np.float32, finite=True),
        state=state,
        action=action,
        joint_vel=joint_vel,
        gripper=action[:, ACTION_DIM_PER_ARM - 1 :: ACTION_DIM_PER_ARM],
        fingertip_pos=r.get("observation/fingertip_pos", (arms, 3), dtype=np.float32, finite=True),
        intrinsics=r.get("observation/intrinsics", (3, 3), dtype=np.float32, finite=True),
        extrinsics=r.get("observation/extrinsics", (4, 4), dtype=np.float32, finite=True),
        object_pose=(r.get("observation/object_pose", (None,), dtype=np.float32, finite=True)
                     if r.has("observation/object_pose") else None),
        wrist_image=(r.get("observation/wrist_image", (None, None, 3), dtype=np.uint8)
                     if r.has("observation/wrist_image") else None),
    )


def with_privileged_state(ep: Episode) -> Episode:
    """The episode with its object poses appended to the robot state: f32[T, A*7 + O*7].

    For privileged policies (the state token then carries where the objects are); raises a
    ``DataError`` naming ``observation/object_pose`` when the dataset does not record it.
    """
    if ep.object_pose is None:
        raise DataError("privileged_state needs the object poses, which this dataset does not record "
                        "(regenerate the demonstrations with mla_jax.sim.make_demos)",
                        dataset=ep.dataset, episode=ep.episode_id, key="observation/object_pose")
    if ep.state is None:
        raise DataError("privileged_state needs the robot state", dataset=ep.dataset, episode=ep.episode_id,
                        key="observation/state")
    return dataclasses.replace(ep, state=np.concatenate([ep.state, ep.object_pose], axis=-1).astype(np.float32))


def standardize_bridge(raw: Mapping[str, Any], spec: DatasetSpec) -> Episode:
    """Bridge V2 (Octo/OpenVLA copy): one arm, EEF state and delta actions already in our layout."""
    r = _Reader(raw, spec.name)
    action = r.get("action", (ACTION_DIM_PER_ARM,), dtype=np.float32, finite=True)
    return Episode(
        dataset=spec.name,
        episode_id=r.episode,
        instruction=r.instruction(spec.language_key),
        num_arms=1,
        image=r.get(f"observation/{spec.image_key}", (None, None, 3), dtype=np.uint8),
        state=r.get("observation/state", (STATE_DIM_PER_ARM,), dtype=np.float32, finite=True),
        action=action,
        gripper=action[:, ACTION_DIM_PER_ARM - 1 :],
    )


def standardize_oxe(raw: Mapping[str, Any], spec: DatasetSpec) -> Episode:
    """Any registry dataset whose layout maps onto ours (single arm, EEF delta actions).

    State: 'eef_pos_euler' as is, 'eef_pos_quat' converted to Euler rpy, anything else absent.
    Actions must be 7-D EEF deltas (``action`` tensor or ``action_keys`` concatenated).
    """
    r = _Reader(raw, spec.name)
    if spec.image_key is None:
        raise r.error("the registry has no image key for this dataset", key="observation/<image>")
    image = r.get(f"observation/{spec.image_key}", (None, None, 3), dtype=np.uint8)
    state = None
    if spec.state_layout in ("eef_pos_euler", "eef_pos_quat") and all(spec.state_keys):
        parts = [r.get(f"observation/{k}", dtype=np.float32, finite=True).reshape(r.length, -1) for k in spec.state_keys]
        state = np.concatenate(parts, axis=1)
        if spec.state_layout == "eef_pos_quat":
            if state.shape[1] != 8:
                raise r.error(f"eef_pos_quat state must have 8 values, got {state.shape[1]}", step=0,
                              key="observation/" + "+".join(spec.state_keys))
            quat = state[:, 3:7] if spec.quat_order == "xyzw" else state[:, [4, 5, 6, 3]]
            state = np.concatenate([state[:, :3], quat_to_euler_xyz(quat), state[:, 7:]], axis=1)
        if state.shape[1] != STATE_DIM_PER_ARM:
            raise r.error(f"state must have {STATE_DIM_PER_ARM} values, got {state.shape[1]}", step=0,
                          key="observation/" + "+".join(spec.state_keys))
    if spec.action_layout != "eef_delta_euler":
        raise r.error(f"action layout {spec.action_layout!r} has no mapping to 7-D EEF deltas", key="action")
    if spec.action_keys:
        action = np.concatenate(
            [r.get(f"action/{k}", dtype=np.float32, finite=True).reshape(r.length, -1) for k in spec.action_keys], 1)
    else:
        action = r.get("action", dtype=np.float32, finite=True).reshape(r.length, -1)
    if action.shape[1] != ACTION_DIM_PER_ARM:
        raise r.error(f"action must have {ACTION_DIM_PER_ARM} values, got {action.shape[1]}", step=0, key="action")
    depth = None
    if spec.depth_key is not None and r.has(f"observation/{spec.depth_key}"):
        depth = r.get(f"observation/{spec.depth_key}", dtype=np.float32).reshape(image.shape[:3])
    return Episode(
        dataset=spec.name, episode_id=r.episode, instruction=r.instruction(spec.language_key), num_arms=1,
        image=image, state=state, action=action, gripper=action[:, ACTION_DIM_PER_ARM - 1 :], depth=depth,
    )


def quat_to_euler_xyz(quat: np.ndarray) -> np.ndarray:
    """Quaternions f32[..., 4] (x, y, z, w) -> extrinsic-xyz Euler angles f32[..., 3] (roll, pitch, yaw)."""
    x, y, z, w = np.moveaxis(np.asarray(quat, np.float64), -1, 0)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1).astype(np.float32)


def step_keys(spec: DatasetSpec, *, wrist_image: bool = False) -> tuple:
    """The step keys a dataset kind reads; the reader drops (and never decodes) the rest.

    The rig's wrist camera is read only with ``wrist_image`` (a policy that uses it); other
    datasets' wrist views are not read.
    """
    if spec.kind == "mla_rig":
        obs = ("image", "depth", "point_cloud", "tactile", "state", "joint_vel", "fingertip_pos",
               "intrinsics", "extrinsics", "object_pose") + (("wrist_image",) if wrist_image else ())
        return tuple(f"observation/{k}" for k in obs) + ("action", "language_instruction")
    keys = [f"observation/{spec.image_key}"] if spec.image_key else []
    if spec.kind == "bridge":
        keys += ["observation/state"]
    else:
        keys += [f"observation/{spec.depth_key}"] if spec.depth_key else []
        keys += [f"observation/{k}" for k in spec.state_keys if k]
    keys += [f"action/{k}" for k in spec.action_keys] if spec.action_keys else ["action"]
    keys.append(spec.language_key)
    return tuple(keys)


_KINDS = {"mla_rig": standardize_rig, "bridge": standardize_bridge, "oxe": standardize_oxe}


def _lookup(tree: Mapping[str, Any], key: str):
    node: Any = tree
    for part in key.split("/"):
        if not isinstance(node, Mapping) or part not in node:
            return None
        node = node[part]
    return node


def _keys(tree: Mapping[str, Any], prefix: str = "") -> list:
    out = []
    for k, v in tree.items():
        out.extend(_keys(v, f"{prefix}{k}/") if isinstance(v, Mapping) else [f"{prefix}{k}"])
    return sorted(out)


def _first_length(tree: Mapping[str, Any]) -> int:
    for v in tree.values():
        if isinstance(v, Mapping):
            n = _first_length(v)
            if n >= 0:
                return n
        else:
            return int(np.shape(v)[0]) if np.ndim(v) else 0
    return -1


def _decode_text(value) -> str:
    if isinstance(value, (bytes, str)):
        return value.decode("utf-8") if isinstance(value, bytes) else value
    value = np.asarray(value)
    if value.dtype.kind in "SOU":
        v = value.item() if value.ndim == 0 else value.reshape(-1)[0]
        return v.decode("utf-8") if isinstance(v, bytes) else str(v)
    codes = value.reshape(-1)
    return bytes(int(c) for c in codes if c != 0).decode("utf-8", errors="replace")


def _fmt(trailing: tuple) -> str:
    return "(" + ", ".join("*" if t is None else str(t) for t in trailing) + ")"

