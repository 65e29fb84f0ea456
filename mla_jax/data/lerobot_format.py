"""LeRobot's on-disk format as this package reads and writes it: paths, ``meta/info.json``, names.

Shared by ``lerobot_reader`` and ``lerobot_writer`` (user documentation: ``mla_jax.data.lerobot``).
Follows LeRobot v0.6 (``src/lerobot/datasets/utils.py``); no import of the ``lerobot`` package.

Feature names <-> our RLDS step keys (what ``standardize.step_keys`` asks for): a LeRobot feature
``a.b`` is the step key ``a/b`` (the first dot becomes a slash: ``observation.state`` ->
``observation/state``, ``observation.images.front`` -> ``observation/images.front``, ``action``
-> ``action``), except the rig's two cameras (``RIG_CAMERAS``), which LeRobot's convention
files under ``observation.images.<camera>``.
"""
from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Any, Mapping, Optional

import numpy as np

from mla_jax.data.errors import DataError

V3 = "v3.0"
V2_VERSIONS = ("v2.0", "v2.1")  # one parquet (and one video per camera) per episode
CODEBASE_VERSIONS = V2_VERSIONS + (V3,)

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PARQUET = "meta/tasks.parquet"  # v3.0
EPISODES_DIR = "meta/episodes"  # v3.0: chunk-XXX/file-XXX.parquet, one row per episode
EPISODES_PATH = EPISODES_DIR + "/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
LEGACY_EPISODES = "meta/episodes.jsonl"  # v2.x
LEGACY_TASKS = "meta/tasks.jsonl"  # v2.x
LEGACY_EPISODES_STATS = "meta/episodes_stats.jsonl"  # v2.1
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
LEGACY_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
LEGACY_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
DEFAULT_CHUNK_SIZE = 1000  # files per chunk directory
DEFAULT_DATA_FILE_MB = 100
DEFAULT_VIDEO_FILE_MB = 200

# Columns every LeRobot frame has (LeRobot's DEFAULT_FEATURES), shape (1,) = a scalar column.
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
VISUAL_DTYPES = ("video", "image")

# The rig's cameras (its RLDS step key -> LeRobot feature); every other rig key follows the rule.
RIG_CAMERAS = {"observation/image": "observation.images.main", "observation/wrist_image": "observation.images.wrist"}
# Columns of the episodes table that carry RLDS ``episode_metadata`` (the rig's task, seed, ...).
EPISODE_METADATA_PREFIX = "episode_metadata/"


def feature_name(step_key: str, kind: str) -> str:
    """The LeRobot feature read for an RLDS step key by a dataset of registry kind ``kind``."""
    if kind == "mla_rig" and step_key in RIG_CAMERAS:
        return RIG_CAMERAS[step_key]
    return step_key.replace("/", ".", 1)


def is_lerobot_dir(path) -> bool:
    """True when ``path`` is a LeRobot dataset root (it has ``meta/info.json``)."""
    return (pathlib.Path(path) / INFO_PATH).is_file()


@dataclasses.dataclass(frozen=True)
class LeRobotInfo:
    """``meta/info.json``, checked. ``features``: {name: {dtype, shape, names, info?}};
    ``splits``: {split: 'start:stop'} episode-index ranges (default ``{'train': '0:N'}``)."""

    codebase_version: str
    fps: float
    features: Mapping[str, Mapping[str, Any]]
    total_episodes: int
    total_frames: int
    chunks_size: int
    data_path: str
    video_path: Optional[str]
    splits: Mapping[str, str]
    robot_type: Optional[str] = None

    @property
    def version(self) -> str:  # what the pipeline keys its statistics cache by (TFDS: the dataset version)
        return self.codebase_version

    def shape(self, feature: str) -> tuple:
        return tuple(int(d) for d in self.features[feature].get("shape") or ())

    def dtype(self, feature: str) -> str:
        return str(self.features[feature]["dtype"])

    @property
    def video_keys(self) -> tuple:
        return tuple(k for k, f in self.features.items() if f.get("dtype") == "video")


def load_info(root, dataset: str) -> LeRobotInfo:
    """Reads and checks ``<root>/meta/info.json``; ``DataError`` naming the file and the field."""
    path = pathlib.Path(root) / INFO_PATH
    if not path.is_file():
        raise DataError(f"no LeRobot dataset at {root} ({INFO_PATH} missing)", dataset=dataset, key=INFO_PATH)
    try:
        raw = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise DataError(f"{path} is unreadable: {error}", dataset=dataset, key=INFO_PATH) from None
    version = raw.get("codebase_version")
    if version not in CODEBASE_VERSIONS:
        raise DataError(f"{path}: unknown codebase_version {version!r} (this reader knows {list(CODEBASE_VERSIONS)})",
                        dataset=dataset, key="codebase_version")
    for field in ("fps", "features", "data_path"):
        if field not in raw:
            raise DataError(f"{path} has no {field!r}", dataset=dataset, key=field)
    features = raw["features"]
    if not isinstance(features, dict) or not all(isinstance(f, dict) and "dtype" in f for f in features.values()):
        raise DataError(f"{path}: 'features' must map names to {{dtype, shape, ...}}", dataset=dataset, key="features")
    fps = float(raw["fps"])
    if fps <= 0:
        raise DataError(f"{path}: fps must be positive, got {raw['fps']}", dataset=dataset, key="fps")
    total = int(raw.get("total_episodes", 0))
    return LeRobotInfo(
        codebase_version=version, fps=fps, features=features, total_episodes=total,
        total_frames=int(raw.get("total_frames", 0)), chunks_size=int(raw.get("chunks_size", DEFAULT_CHUNK_SIZE)),
        data_path=str(raw["data_path"]), video_path=raw.get("video_path"),
        splits=dict(raw.get("splits") or {"train": f"0:{total}"}), robot_type=raw.get("robot_type"))


def next_chunk_file(chunk_index: int, file_index: int, chunks_size: int) -> tuple:
    """The (chunk, file) indices after these (LeRobot's ``update_chunk_file_indices``)."""
    return (chunk_index + 1, 0) if file_index == chunks_size - 1 else (chunk_index, file_index + 1)


def numpy_dtype(dtype: str) -> np.dtype:
    """A LeRobot numeric dtype string ('float32', 'int64', 'bool', ...) as numpy's; visual -> uint8."""
    return np.dtype(np.uint8) if dtype in VISUAL_DTYPES else np.dtype(dtype)
