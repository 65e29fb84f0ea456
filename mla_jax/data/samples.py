"""One standardized episode -> its training samples (numpy, leading axis S).

A sample is an anchor frame's observation, the action chunk from it (normalized), and for
post-training the next keyframe's image, foreground mask, point cloud and tactile reading.
Images stay uint8 at the dataset's resolution here; ``pipeline`` resizes them in the TF graph
(intrinsics are already rescaled for ``image_size``).
"""
from __future__ import annotations

import dataclasses
from typing import Dict, Optional

import numpy as np

from mla_jax.data import actions as act
from mla_jax.data.config import ForegroundConfig, KeyframeConfig, PointCloudConfig
from mla_jax.data.errors import DataError
from mla_jax.data.keyframes import discover_keyframes, next_keyframe_after
from mla_jax.data.normalization import DatasetStatistics, normalize
from mla_jax.data.pointcloud import cloud_from_depth, foreground_mask, process_cloud, resize_intrinsics
from mla_jax.data.standardize import Episode
from mla_jax.types import ACTION_DIM_PER_ARM, STATE_DIM_PER_ARM, TACTILE_DIM_PER_ARM

STAGES = ("pretrain", "sft", "post")


@dataclasses.dataclass(frozen=True)
class SampleOptions:
    """Per-dataset sample construction (the model's shapes plus the dataset's transforms)."""

    stage: str
    image_size: int
    num_points: int
    num_arms: int
    action_horizon: int
    action_source: str  # 'recorded' | 'keyframe'
    anchors: str  # 'keyframes' | 'all'
    rotation: str = "delta"
    keyframes: KeyframeConfig = KeyframeConfig()
    point_cloud: PointCloudConfig = PointCloudConfig()
    foreground: ForegroundConfig = ForegroundConfig()
    state_dim: Optional[int] = None  # the model's state width (None: num_arms * 7)
    wrist_image: bool = False  # the model reads the wrist camera (else a 1x1 absent placeholder)
    object_positions: bool = False  # emit 'object_position' (the auxiliary loss's target)

    def __post_init__(self):
        if self.stage not in STAGES:
            raise ValueError(f"stage must be one of {STAGES}, got {self.stage!r}")
        if self.action_horizon < 1 or self.image_size < 1 or self.num_points < 1 or self.num_arms not in (1, 2):
            raise ValueError(f"bad SampleOptions shapes: {self}")


def anchors_and_actions(ep: Episode, opts: SampleOptions):
    """Anchor frames, their raw (unnormalized) action chunks, masks, and next keyframes.

    Returns (anchors i64[S], actions f32[S, H, A*7], mask bool[S, H], next_kf i64[S] (-1: none)).
    """
    keyframes = discover_keyframes(ep.gripper, ep.joint_vel, opts.keyframes, state=ep.state, tactile=ep.tactile)
    t = ep.length
    if opts.anchors == "keyframes":
        anchors = np.concatenate([[0], keyframes[:-1]]).astype(np.int64)
    elif opts.action_source == "keyframe":
        anchors = np.arange(0, max(t - 1, 0), dtype=np.int64)  # every frame with a later keyframe
    else:
        anchors = np.arange(t, dtype=np.int64)
    next_kf = next_keyframe_after(keyframes, t)[anchors]
    if opts.action_source == "keyframe":
        if ep.state is None:
            raise DataError("keyframe actions need the robot state", dataset=ep.dataset, episode=ep.episode_id,
                            key="observation/state")
        actions, mask = act.keyframe_action_chunks(ep.state, ep.gripper, anchors, keyframes, opts.action_horizon,
                                                   ep.num_arms, opts.rotation)
    else:
        if ep.action is None:
            raise DataError("recorded actions missing", dataset=ep.dataset, episode=ep.episode_id, key="action")
        actions, mask = act.recorded_action_chunks(ep.action, anchors, opts.action_horizon)
    return anchors, actions, mask, next_kf


def episode_samples(ep: Episode, stats: Optional[DatasetStatistics], opts: SampleOptions) -> Dict[str, np.ndarray]:
    """All samples of one episode as a dict of arrays with leading axis S (see ``SAMPLE_KEYS``)."""
    anchors, actions, mask, next_kf = anchors_and_actions(ep, opts)
    s = len(anchors)
    arms = ep.num_arms
    if arms > opts.num_arms:
        raise DataError(f"episode has {arms} arms but the model has {opts.num_arms}", dataset=ep.dataset,
                        episode=ep.episode_id, key="episode_metadata/num_arms")
    if stats is not None:
        actions = normalize(actions, stats.action)
    out: Dict[str, np.ndarray] = {"actions": _pad_arms(actions, arms, opts.num_arms, ACTION_DIM_PER_ARM)}
    out["action_mask"] = mask

    h, w = ep.image.shape[1:3]
    out["image"] = ep.image[anchors]
    out["image_present"] = np.ones(s, bool)
    if opts.wrist_image and ep.wrist_image is not None:
        out["wrist_image"] = ep.wrist_image[anchors]
        out["wrist_image_present"] = np.ones(s, bool)
    else:  # resized to the model's size in the pipeline when the model reads it
        out["wrist_image"] = np.zeros((s, 1, 1, 3), np.uint8)
        out["wrist_image_present"] = np.zeros(s, bool)
    if ep.state is not None:
        state = ep.state[anchors]
        if stats is not None and stats.state is not None:
            state = normalize(state, stats.state)
        want = opts.state_dim or opts.num_arms * STATE_DIM_PER_ARM
        if state.shape[-1] == arms * STATE_DIM_PER_ARM and want == opts.num_arms * STATE_DIM_PER_ARM:
            out["state"] = _pad_arms(state, arms, opts.num_arms, STATE_DIM_PER_ARM)
        elif state.shape[-1] == want:  # a privileged state (object poses appended) is not padded per arm
            out["state"] = state.astype(np.float32)
        else:
            raise DataError(f"state has {state.shape[-1]} values per frame, the model's state_dim is {want}",
                            dataset=ep.dataset, episode=ep.episode_id, key="observation/state")
        out["state_present"] = np.ones(s, bool)
    else:
        out["state"] = np.zeros((s, opts.state_dim or opts.num_arms * STATE_DIM_PER_ARM), np.float32)
        out["state_present"] = np.zeros(s, bool)
    if ep.intrinsics is not None and ep.extrinsics is not None:
        out["intrinsics"] = resize_intrinsics(ep.intrinsics[anchors], (h, w), (opts.image_size, opts.image_size))
        out["extrinsics"] = ep.extrinsics[anchors].astype(np.float32)
    else:
        out["intrinsics"] = np.broadcast_to(np.eye(3, dtype=np.float32), (s, 3, 3)).copy()
        out["extrinsics"] = np.broadcast_to(np.eye(4, dtype=np.float32), (s, 4, 4)).copy()
    out["fingertip_pos"] = (_pad_arms(ep.fingertip_pos[anchors], arms, opts.num_arms, None)
                            if ep.fingertip_pos is not None else np.zeros((s, opts.num_arms, 3), np.float32))

    multisensory = opts.stage != "pretrain"
    clouds = _CloudCache(ep, opts)
    if multisensory:
        out["point_cloud"], out["point_cloud_present"] = clouds.stack(anchors)
        out["tactile"], out["tactile_present"] = _tactile(ep, anchors, opts.num_arms)
    else:  # pretraining reserves these slots as empty tokens
        out["point_cloud"] = np.zeros((s, opts.num_points, 3), np.float32)
        out["point_cloud_present"] = np.zeros(s, bool)
        out["tactile"] = np.zeros((s, opts.num_arms, TACTILE_DIM_PER_ARM), np.float32)
        out["tactile_present"] = np.zeros(s, bool)

    if opts.stage == "post":
        present = next_kf >= 0
        nxt = np.where(present, next_kf, anchors)  # placeholder frames are masked by 'present'
        out["future_image"] = ep.image[nxt]
        if ep.depth is not None:
            out["future_foreground"] = np.stack([
                foreground_mask(ep.depth[i], _at(ep.intrinsics, i), _at(ep.extrinsics, i), opts.foreground)
                for i in nxt.tolist()])
        else:
            out["future_foreground"] = np.ones((s, h, w), bool)
        out["future_point_cloud"], _ = clouds.stack(nxt)
        out["future_tactile"], _ = _tactile(ep, nxt, opts.num_arms)
        out["future_present"] = present
    if opts.object_positions:
        out["object_position"] = object_positions(ep, anchors, stats)
    out["instruction"] = np.asarray([ep.instruction.encode("utf-8")] * s, dtype=object)
    return out


def object_positions(ep: Episode, frames: np.ndarray, stats: Optional[DatasetStatistics]) -> np.ndarray:
    """The task objects' positions at ``frames``: f32[S, O, 3], in the units of the normalized
    state's first arm's end-effector xyz (the affine map of its bounds (low, high) to [-1, 1], not
    clipped: an object may lie outside the hand's range), so the target and the state agree.

    Raises ``DataError`` naming ``observation/object_pose`` when the dataset records no poses.
    """
    if ep.object_pose is None or ep.object_pose.shape[-1] % 7:
        raise DataError("the object-position loss needs the object poses (xyz + quaternion each), which this "
                        "dataset does not record: regenerate it with mla_jax.sim.make_demos",
                        dataset=ep.dataset, episode=ep.episode_id, key="observation/object_pose")
    xyz = ep.object_pose[frames].reshape(len(frames), -1, 7)[..., :3].astype(np.float32)
    if stats is not None and stats.state is not None:
        low, high = np.asarray(stats.state.lo[:3], np.float32), np.asarray(stats.state.hi[:3], np.float32)
        xyz = 2.0 * (xyz - low) / np.maximum(high - low, 1e-6) - 1.0
    return xyz.astype(np.float32)


def _at(x: Optional[np.ndarray], i: int) -> Optional[np.ndarray]:
    return None if x is None else x[i]


def _pad_arms(x: np.ndarray, arms: int, model_arms: int, per_arm: Optional[int]) -> np.ndarray:
    """Zero-pads the arm axis: flat f32[..., arms*per_arm] or per-arm f32[..., arms, k] (per_arm None)."""
    if arms == model_arms:
        return x.astype(np.float32)
    if per_arm is None:
        pad = np.zeros(x.shape[:-2] + (model_arms - arms, x.shape[-1]), np.float32)
        return np.concatenate([x, pad], axis=-2).astype(np.float32)
    pad = np.zeros(x.shape[:-1] + ((model_arms - arms) * per_arm,), np.float32)
    return np.concatenate([x, pad], axis=-1).astype(np.float32)


def _tactile(ep: Episode, frames: np.ndarray, model_arms: int):
    s = len(frames)
    if ep.tactile is None:
        return np.zeros((s, model_arms, TACTILE_DIM_PER_ARM), np.float32), np.zeros(s, bool)
    return _pad_arms(ep.tactile[frames], ep.num_arms, model_arms, None), np.ones(s, bool)


class _CloudCache:
    """Per-frame point clouds of an episode, each computed at most once (anchor and target share)."""

    def __init__(self, ep: Episode, opts: SampleOptions):
        self.ep, self.opts, self.cache = ep, opts, {}

    def frame(self, i: int):
        if i not in self.cache:
            ep, n, cfg = self.ep, self.opts.num_points, self.opts.point_cloud
            if ep.point_cloud is not None:
                self.cache[i] = process_cloud(ep.point_cloud[i], n, cfg)
            elif ep.depth is not None and ep.intrinsics is not None and ep.extrinsics is not None:
                self.cache[i] = cloud_from_depth(ep.depth[i], ep.intrinsics[i], ep.extrinsics[i], n, cfg)
            else:
                self.cache[i] = (np.zeros((n, 3), np.float32), False)
        return self.cache[i]

    def stack(self, frames: np.ndarray):
        pairs = [self.frame(i) for i in np.asarray(frames).tolist()]
        return np.stack([p for p, _ in pairs]), np.asarray([ok for _, ok in pairs], bool)


def sample_keys(stage: str, object_positions: bool = False):
    """The keys of ``episode_samples`` for a stage (and options), in a fixed order."""
    keys = ["image", "image_present", "wrist_image", "wrist_image_present", "state", "state_present", "intrinsics", "extrinsics", "fingertip_pos",
            "point_cloud", "point_cloud_present", "tactile", "tactile_present", "actions", "action_mask"]
    if stage == "post":
        keys += ["future_image", "future_foreground", "future_point_cloud", "future_tactile", "future_present"]
    if object_positions:
        keys.append("object_position")
    return keys + ["instruction"]
