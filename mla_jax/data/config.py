"""Configuration of the data pipeline as plain frozen dataclasses (hashable, JSON-able).

A ``DataConfig`` names the datasets to read, each with a sampling weight, and the transforms
applied to every one of them. Everything that changes the numbers a model sees (keyframe rule,
action construction, point-cloud processing) lives here, so that the normalization cache key
can be a hash of it.
"""
from __future__ import annotations

import dataclasses
from typing import Optional, Tuple


@dataclasses.dataclass(frozen=True)
class KeyframeConfig:
    """The keyframe rule (see ``keyframes.discover_keyframes``).

    mode: 'peract' (gripper change, last frame, joints stopped) or 'dense' (every frame, the
      'adjacent frames' ablation).
    stopping_delta: |qvel| tolerance (rad/s) under which all joints count as stopped.
    stop_buffer: frames to wait after a stop before another stop can be a keyframe.
    min_gap: keyframes closer than this many frames are merged (the earlier is dropped).
    gripper_threshold: the gripper signal is binarized at this value before change detection.
    """

    mode: str = "peract"
    stopping_delta: float = 0.1
    stop_buffer: int = 4
    min_gap: int = 2
    gripper_threshold: float = 0.5

    def __post_init__(self):
        if self.mode not in ("peract", "dense"):
            raise ValueError(f"KeyframeConfig.mode must be 'peract' or 'dense', got {self.mode!r}")
        if self.min_gap < 1 or self.stop_buffer < 0:
            raise ValueError(f"KeyframeConfig: min_gap >= 1 and stop_buffer >= 0 required, got {self}")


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
    privileged_state: append the recorded object poses (the rig's ``observation/object_pose``) to the
      robot state, for privileged policies that bypass perception.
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
    privileged_state: bool = False
    cache_samples: bool = False

    def __post_init__(self):
        if not self.datasets:
            raise ValueError("DataConfig.datasets is empty")
        names = [d.name for d in self.datasets]
        if len(set(names)) != len(names):
            raise ValueError(f"DataConfig.datasets names must be unique, got {names}")
        if sum(d.weight for d in self.datasets) <= 0:
            raise ValueError(f"DataConfig.datasets weights sum to zero: {names}")
        if self.rotation not in ("delta", "absolute"):
            raise ValueError(f"DataConfig.rotation must be 'delta' or 'absolute', got {self.rotation!r}")
