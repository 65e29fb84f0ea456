"""Configuration of the data pipeline as plain frozen dataclasses (hashable, JSON-able).

A ``DataConfig`` names the datasets to read, each with a sampling weight, and the transforms
applied to every one of them. Everything that changes the numbers a model sees (keyframe rule,
action construction, point-cloud processing) lives here, so that the normalization cache key
can be a hash of it.
"""
from __future__ import annotations

import dataclasses
from typing import Optional, Tuple


KEYFRAME_MODES = ("peract", "rig", "dense")


@dataclasses.dataclass(frozen=True)
class KeyframeConfig:
    """The keyframe rule (see ``keyframes.discover_keyframes``).

    mode: 'peract' (gripper change, last frame, joints stopped), 'rig' (gripper command change,
      hand at rest after moving, contact force crossings, last frame; for demonstrations whose
      joint velocities never look stopped, such as our rig's servoed experts) or 'dense' (every
      frame, the 'adjacent frames' ablation). None: each dataset's registry default
      (``DatasetSpec.default_keyframe_mode``: 'rig' for ``mla_rig_*``, else 'peract');
      ``discover_keyframes`` called with None uses 'peract'.
    min_gap: keyframes closer than this many frames are merged (the earlier is dropped).

    'peract' only:
    stopping_delta: |qvel| tolerance (rad/s) under which all joints count as stopped.
    stop_buffer: frames to wait after a stop before another stop can be a keyframe.
    gripper_threshold: the gripper signal is binarized at this value before change detection.

    'rig' only (speeds are per frame, from consecutive states' xyz and wrapped rpy):
    rest_speed / rest_rot_speed: the hand is at rest when it moved less than this (m, rad per frame);
    move_speed / move_rot_speed: it is moving when it moved more (either); a keyframe is the first
      rest frame after a moving one (per arm).
    slowdown: also a keyframe when a moving hand's motion (in units of the moving thresholds)
      drops below this fraction of the frame before's: waypoints passed without stopping
      (None: only full rests).
    gripper_delta: a gripper command change larger than this starts or continues a change; the
      frame where a change starts and, after a ramp of changes, the first frame without one are
      keyframes.
    contact_force: newtons of tactile normal force (max over an arm's pads) at which contact
      begins; it ends below ``contact_release * contact_force``; both crossings are keyframes
      (None: no contact events).
    shear_force: the same for the pads' shear magnitude (pushing or dragging a held object;
      None: no shear events).
    contact_frames: a crossing counts when the force stays beyond the threshold this many
      frames (the first of them is the keyframe; fewer at the episode's end).
    """

    mode: Optional[str] = None
    stopping_delta: float = 0.1
    stop_buffer: int = 4
    min_gap: int = 2
    gripper_threshold: float = 0.5
    rest_speed: float = 0.005
    rest_rot_speed: float = 0.02
    move_speed: float = 0.008
    move_rot_speed: float = 0.04
    slowdown: Optional[float] = 0.5
    gripper_delta: float = 1e-3
    contact_force: Optional[float] = 1.0
    contact_release: float = 0.5
    shear_force: Optional[float] = 3.0
    contact_frames: int = 2

    def __post_init__(self):
        if self.mode is not None and self.mode not in KEYFRAME_MODES:
            raise ValueError(f"KeyframeConfig.mode must be one of {KEYFRAME_MODES} or None, got {self.mode!r}")
        if self.min_gap < 1 or self.stop_buffer < 0:
            raise ValueError(f"KeyframeConfig: min_gap >= 1 and stop_buffer >= 0 required, got {self}")
        if not (0 <= self.rest_speed <= self.move_speed and 0 <= self.rest_rot_speed <= self.move_rot_speed):
            raise ValueError(f"KeyframeConfig: 0 <= rest_speed <= move_speed and 0 <= rest_rot_speed <= "
                             f"move_rot_speed required, got {self}")
        if self.contact_frames < 1:
            raise ValueError(f"KeyframeConfig.contact_frames must be >= 1, got {self.contact_frames}")
        if not 0 < self.contact_release <= 1:
            raise ValueError(f"KeyframeConfig.contact_release must be in (0, 1], got {self.contact_release}")

    def resolved(self, default_mode: str) -> "KeyframeConfig":
        """This rule with ``mode`` None replaced by ``default_mode`` (a dataset's default)."""
        return self if self.mode is not None else dataclasses.replace(self, mode=default_mode)

    def cache_dict(self) -> dict:
        """The fields the (resolved) rule reads, for cache keys: a 'peract' rule keys as it did
        before the 'rig' fields existed, so its cached statistics stay valid."""
        fields = {"mode": self.mode, "min_gap": self.min_gap}
        if self.mode in (None, "peract"):
            fields.update(stopping_delta=self.stopping_delta, stop_buffer=self.stop_buffer,
                          gripper_threshold=self.gripper_threshold)
        elif self.mode == "rig":
            fields.update({k: getattr(self, k) for k in _RIG_FIELDS})
        if self.mode in (None, "peract", "dense"):  # the order of the original asdict()
            fields = {k: fields.get(k, getattr(self, k)) for k in _PERACT_FIELDS}
        return fields


_PERACT_FIELDS = ("mode", "stopping_delta", "stop_buffer", "min_gap", "gripper_threshold")
_RIG_FIELDS = ("rest_speed", "rest_rot_speed", "move_speed", "move_rot_speed", "slowdown", "gripper_delta",
               "contact_force", "contact_release", "shear_force", "contact_frames")


@dataclasses.dataclass(frozen=True)
class PointCloudConfig:
    """How a cloud is made from depth (or resampled from a stored one).

    workspace_bounds: (xmin, ymin, zmin, xmax, ymax, zmax) world-frame crop, metres; None keeps all.
    voxel_size: open3d voxel down-sampling before FPS (metres); None skips it.
    outlier_neighbors / outlier_std_ratio: open3d statistical outlier removal; neighbors 0 skips it.
    max_depth: depth beyond this (metres) is treated as no hit.
    """

    workspace_bounds: Optional[Tuple[float, float, float, float, float, float]] = None
    voxel_size: Optional[float] = None
    outlier_neighbors: int = 0
    outlier_std_ratio: float = 2.0
    max_depth: float = 10.0


@dataclasses.dataclass(frozen=True)
class ForegroundConfig:
    """Foreground of the next-keyframe image, from depth (the future-image loss is taken on it).

    A pixel is foreground when its depth is a valid hit (0 < depth < max_depth) and either
    * ``table_height`` is set and the pixel's world point lies above ``table_height + margin``
      (needs extrinsics; removes the table plane and the floor), or
    * ``table_height`` is None and the pixel is closer than ``max_depth`` (far walls and sky out).
    """

    table_height: Optional[float] = 0.0
    margin: float = 0.005
    max_depth: float = 3.0


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """One dataset of a mixture.

    name: the registry key (``registry.get_spec``), e.g. 'bridge_dataset' or 'mla_rig_push'.
    path: the TFDS version directory, e.g. '/data/bridge_dataset/1.0.0'.
    weight: sampling weight in the mixture (normalized over the mixture).
    action_source: 'recorded' (the dataset's own per-step action) or 'keyframe' (from the state at
      the anchor frame to the next keyframe's state). None picks the registry default.
    anchors: 'keyframes' (samples at frame 0 and every keyframe but the last) or 'all' (every frame).
      None picks 'keyframes' for keyframe actions and 'all' for recorded actions.
    """

    name: str
    path: str
    weight: float = 1.0
    action_source: Optional[str] = None
    anchors: Optional[str] = None

    def __post_init__(self):
        if self.weight < 0:
            raise ValueError(f"DatasetConfig {self.name!r}: weight must be >= 0, got {self.weight}")
        if self.action_source not in (None, "recorded", "keyframe"):
            raise ValueError(f"DatasetConfig {self.name!r}: action_source {self.action_source!r}")
        if self.anchors not in (None, "keyframes", "all"):
            raise ValueError(f"DatasetConfig {self.name!r}: anchors {self.anchors!r}")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """The datasets and the transforms shared by all of them.

    rotation: 'delta' (wrapped difference of Euler angles between anchor and target) or 'absolute'
      (the target's Euler angles, as the HybridVLA/MLA released code does).
    max_text_len: prompt tokens per sample (the tokenizer wraps the instruction in the prompt).
    truncate_text: cut prompts longer than max_text_len instead of raising.
    shuffle_buffer: samples held by the shuffle buffer (0 disables sample shuffling).
    episode_shuffle_buffer: episodes held by the episode shuffle buffer.
    stats_cache_dir: where normalization statistics are cached; None uses ~/.cache/mla_jax/data_stats.
    skip_bad_episodes: an episode that fails its checks (missing key, wrong shape or dtype, NaN/inf) is
      left out with a warning that counts it, instead of stopping with its error.
    statistics_file: take the normalization statistics from this file instead of computing them:
      a checkpoint's or OpenVLA's ``dataset_statistics.json`` (per dataset name) or openpi's
      ``norm_stats.json`` (one dataset; used for the only dataset configured).
    privileged_state: append the recorded object poses (the rig's ``observation/object_pose``) to the
      robot state, for privileged policies that bypass perception.
    object_positions: also deliver the recorded object positions as a training target
      (``Batch.object_position``, for ``config.loss.object_position_weight``); the policy's inputs
      do not change.
    action_bounds: the action normalization rule, 'quantile' ([q01, q99]) or 'minmax' ([min, max]);
      '' uses each dataset's registry default (``DatasetSpec.default_action_bounds``).
    cache_samples: keep every episode's processed samples in memory after the first pass (decoding,
      point-cloud FPS and image resizing then run once, not once per epoch); for datasets that fit
      in memory, such as the rig's demonstrations.
    """

    datasets: Tuple[DatasetConfig, ...]
    keyframes: KeyframeConfig = KeyframeConfig()
    point_cloud: PointCloudConfig = PointCloudConfig()
    foreground: ForegroundConfig = ForegroundConfig()
    rotation: str = "delta"
    max_text_len: int = 64
    truncate_text: bool = True
    shuffle_buffer: int = 2048
    episode_shuffle_buffer: int = 64
    stats_cache_dir: Optional[str] = None
    statistics_file: str = ""
    skip_bad_episodes: bool = False
    privileged_state: bool = False
    object_positions: bool = False
    cache_samples: bool = False
    action_bounds: str = ""

    def __post_init__(self):
        if not self.datasets:
            raise ValueError("DataConfig.datasets is empty")
        names = [d.name for d in self.datasets]
        if len(set(names)) != len(names):
            raise ValueError(f"DataConfig.datasets names must be unique, got {names}")
        if sum(d.weight for d in self.datasets) <= 0:
            raise ValueError(f"DataConfig.datasets weights sum to zero: {names}")
        if self.action_bounds not in ("", "quantile", "minmax"):
            raise ValueError(f"DataConfig.action_bounds must be '', 'quantile' or 'minmax', got {self.action_bounds!r}")
        if self.rotation not in ("delta", "absolute"):
            raise ValueError(f"DataConfig.rotation must be 'delta' or 'absolute', got {self.rotation!r}")
