"""Writes the rig's demonstrations as a LeRobot v3.0 dataset (``write_lerobot_dataset``).

Takes the episode dicts ``mla_jax.sim.rlds_writer.write_rlds_dataset`` takes (validated by the
same ``episode_to_example``), so ``make_demos --format lerobot`` only picks the writer. The
layout written (feature names, files, metadata): ``mla_jax.data.lerobot``.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Mapping, Optional

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from mla_jax.data import lerobot_format as fmt
from mla_jax.data.lerobot_video import VideoFileWriter, VideoOptions, video_info
from mla_jax.sim.rlds_writer import (_move_into_place, episode_to_example, observation_layout, remove_stale_temporaries,
                                     with_final_metadata)
from mla_jax.types import ACTION_DIM_PER_ARM

LEROBOT_DIRNAME = "lerobot"  # the dataset root is <out_dir>/<name>/lerobot (the RLDS one: <out_dir>/<name>/1.0.0)
RIG_METADATA_PATH = "meta/mla_rig.json"  # what RLDS keeps in info.metadata (layout, counts, the run's settings)
_NAME_RE = re.compile(r"^[a-z][a-z0-9_]*$")
_IMAGE_KEYS = ("image", "wrist_image")
_AXIS_NAMES = {"depth": ["height", "width"], "point_cloud": ["point", "xyz"], "tactile": ["arm", "value"],
               "fingertip_pos": ["arm", "xyz"], "intrinsics": ["row", "col"], "extrinsics": ["row", "col"]}
_POSE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")


def rig_feature(obs_key: str) -> str:
    """The LeRobot feature of one of the rig's observation keys ('image' -> 'observation.images.main')."""
    return fmt.feature_name(f"observation/{obs_key}", "mla_rig")


def write_lerobot_dataset(
    episodes: Iterable[Mapping[str, Any]],
    out_dir,
    name: str,
    *,
    image_hw: tuple = (64, 64),
    num_arms: int = 1,
    num_points: int = 1024,
    num_objects: int = 0,
    overwrite: bool = False,
    description: Optional[str] = None,
    final_metadata: Optional[Callable[[], Mapping[str, Any]]] = None,
    fps: Optional[int] = None,
    video: VideoOptions = VideoOptions(),
    data_file_mb: float = fmt.DEFAULT_DATA_FILE_MB,
    video_file_mb: float = fmt.DEFAULT_VIDEO_FILE_MB,
    chunks_size: int = fmt.DEFAULT_CHUNK_SIZE,
    robot_type: str = "mla_rig",
    **metadata: Any,
) -> Path:
    """Writes episodes as the LeRobot v3.0 dataset ``out_dir/name/lerobot``; returns that root.

    Args:
      episodes: dicts as ``rlds_writer.write_rlds_dataset`` takes them (``observation`` arrays
        ``[T, ...]`` keyed as ``rlds_writer.observation_layout``, ``action`` f32[T, A*7],
        ``language_instruction``, ``task``, ``seed``, ``success``; optional ``reward``,
        ``discount``, ``is_terminal``); consumed once, lazily.
      image_hw, num_arms, num_points, num_objects: the layout (as ``write_rlds_dataset``).
      fps: frames per second (LeRobot's ``fps``, an int); None: ``round(1 / metadata['control_dt'])``
        when given, else 10.
      video: how the cameras are encoded (``VideoOptions``; default near-lossless H.264 4:4:4).
      data_file_mb, video_file_mb, chunks_size: a new data/video file is started once the current
        one reaches this size; ``chunks_size`` files per chunk directory (LeRobot's defaults).
      overwrite, description, final_metadata, **metadata: as ``write_rlds_dataset``; the metadata
        goes to ``meta/mla_rig.json``.

    The dataset is written into a hidden temporary directory beside the target and renamed into
    place at the end. Raises ``FileExistsError`` (exists and not ``overwrite``) or ``ValueError``
    naming the episode and key on malformed input (``rlds_writer.episode_to_example``).
    """
    if not _NAME_RE.match(name):
        raise ValueError(f"dataset name must be snake_case ([a-z][a-z0-9_]*), got {name!r}")
    try:
        json.dumps(metadata)
    except TypeError as err:
        raise ValueError(f"metadata must be JSON-serialisable: {err}") from None
    if fps is None:
        fps = int(round(1.0 / float(metadata["control_dt"]))) if metadata.get("control_dt") else 10
    if int(fps) <= 0:
        raise ValueError(f"fps must be a positive integer, got {fps!r}")
    layout = observation_layout(image_hw, num_arms, num_points, num_objects)
    parent = Path(out_dir) / name
    final = parent / LEROBOT_DIRNAME
    if final.exists() and not overwrite:
        raise FileExistsError(f"dataset already exists at {final} (pass overwrite=True to replace it)")
    parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(parent, LEROBOT_DIRNAME)
    tmp = Path(tempfile.mkdtemp(prefix=f".{LEROBOT_DIRNAME}.tmp-{os.getpid()}-", dir=parent))
    try:
        writer = _Writer(tmp, layout, int(num_arms), int(fps), video, data_file_mb, video_file_mb, int(chunks_size))
        try:
            for index, episode in enumerate(episodes):
                writer.add(episode, index)
        finally:
            writer.close()
        if writer.num_episodes == 0:
            raise ValueError(f"no episodes were given for dataset {name!r}")
        metadata = with_final_metadata(metadata, final_metadata)
        writer.finish(robot_type, {
            **metadata, "description": description or f"MLA rig demonstrations ({name}).",
            "image_hw": [int(image_hw[0]), int(image_hw[1])], "num_arms": int(num_arms), "num_points": int(num_points),
            "num_objects": int(num_objects), "num_episodes": writer.num_episodes, "num_steps": writer.num_frames,
            "num_success": writer.num_success, "wrist_image_present": bool(writer.wrist)})
        _move_into_place(tmp, final, overwrite)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return final


class _Writer:
    """The open files of one dataset being written, and what ``meta/`` will record."""

    def __init__(self, root: Path, layout, num_arms, fps, video, data_mb, video_mb, chunks_size):
        self.root, self.layout, self.num_arms, self.fps = root, layout, num_arms, fps
        self.video, self.video_mb, self.chunks_size = video, video_mb, chunks_size
        self.data = _RollingParquet(root, fmt.DATA_PATH, data_mb, chunks_size)
        self.videos: Dict[str, _RollingVideo] = {}
        self.tasks: Dict[str, int] = {}
        self.rows: List[dict] = []
        self.stats = _Stats()
        self.wrist: Optional[bool] = None
        self.num_episodes = self.num_frames = self.num_success = 0

    def add(self, episode: Mapping[str, Any], index: int) -> None:
        example = episode_to_example(episode, self.layout, self.num_arms, index=index)  # validates
        present = "wrist_image" in episode.get("observation", {})
        if self.wrist is None:
            self.wrist = present
        elif self.wrist != present:
            raise ValueError(f"episode {index}: wrist_image given in some episodes and not in others")
        steps, meta = example["steps"], example["episode_metadata"]
        obs, t = steps["observation"], len(steps["action"])
        text = steps["language_instruction"][0]
        task_index = self.tasks.setdefault(text, len(self.tasks))
        frames = np.arange(t)
        columns = {
            "timestamp": np.asarray(frames / self.fps, np.float32), "frame_index": frames.astype(np.int64),
            "episode_index": np.full(t, index, np.int64), "index": (self.num_frames + frames).astype(np.int64),
            "task_index": np.full(t, task_index, np.int64),
        }
        for key in self.layout:
            if key not in _IMAGE_KEYS:
                columns[rig_feature(key)] = obs[key]
        columns["action"] = steps["action"]
        columns["next.reward"] = steps["reward"]
        columns["next.done"] = steps["is_last"]
        for feature, values in columns.items():
            if feature not in fmt.DEFAULT_FEATURES:
                self.stats.add(feature, values)
        chunk, file = self.data.write(pa.table({k: _arrow(v) for k, v in columns.items()}))
        row = {"episode_index": index, "tasks": [text], "length": t, "data/chunk_index": chunk,
               "data/file_index": file, "dataset_from_index": self.num_frames, "dataset_to_index": self.num_frames + t}
        for key in _IMAGE_KEYS if self.wrist else _IMAGE_KEYS[:1]:
            feature = rig_feature(key)
            if feature not in self.videos:
                self.videos[feature] = _RollingVideo(self.root, feature, self.fps, self.layout[key][0][:2], self.video,
                                                     self.video_mb, self.chunks_size)
            c, f, start, stop = self.videos[feature].append(obs[key])
            row.update({f"videos/{feature}/chunk_index": c, f"videos/{feature}/file_index": f,
                        f"videos/{feature}/from_timestamp": start, f"videos/{feature}/to_timestamp": stop})
            self.stats.add_images(feature, obs[key])
        row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                    f"{fmt.EPISODE_METADATA_PREFIX}task": str(meta["task"]),
                    f"{fmt.EPISODE_METADATA_PREFIX}seed": int(meta["seed"]),
                    f"{fmt.EPISODE_METADATA_PREFIX}success": bool(meta["success"]),
                    f"{fmt.EPISODE_METADATA_PREFIX}num_arms": int(meta["num_arms"])})
        self.rows.append(row)
        self.num_episodes += 1
        self.num_frames += t
        self.num_success += int(bool(meta["success"]))

    def close(self) -> None:
        self.data.close()
        for v in self.videos.values():
            v.close()

    def finish(self, robot_type: str, rig_metadata: dict) -> None:
        """Writes ``meta/`` once every episode is in: info, stats, tasks, episodes, the rig's metadata."""
        meta = self.root / "meta"
        meta.mkdir(parents=True, exist_ok=True)
        episodes = self.root / fmt.EPISODES_PATH.format(chunk_index=0, file_index=0)
        episodes.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_episodes_table(self.rows), episodes)
        pq.write_table(_tasks_table(self.tasks), self.root / fmt.TASKS_PARQUET)
        (self.root / fmt.STATS_PATH).write_text(json.dumps(self.stats.to_json(), indent=1))
        info = {
            "codebase_version": fmt.V3, "robot_type": robot_type, "total_episodes": self.num_episodes,
            "total_frames": self.num_frames, "total_tasks": len(self.tasks), "chunks_size": self.chunks_size,
            "data_files_size_in_mb": self.data.limit_mb, "video_files_size_in_mb": self.video_mb, "fps": self.fps,
            "splits": {"train": f"0:{self.num_episodes}"}, "data_path": fmt.DATA_PATH, "video_path": fmt.VIDEO_PATH,
            "features": self._features(),
        }
        (self.root / fmt.INFO_PATH).write_text(json.dumps(info, indent=4))
        (self.root / RIG_METADATA_PATH).write_text(json.dumps(rig_metadata, indent=1))

    def _features(self) -> dict:
        a = self.num_arms
        pose = [f"arm{i}.{n}" for i in range(a) for n in _POSE_NAMES]
        out = {}
        for feature, rolling in self.videos.items():
            h, w = rolling.hw
            out[feature] = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                            "info": video_info(rolling.first_path)}
        for key, (shape, _) in self.layout.items():
            if key in _IMAGE_KEYS:
                continue
            names = pose if key == "state" else _AXIS_NAMES.get(key)
            out[rig_feature(key)] = {"dtype": "float32", "shape": list(shape), "names": names}
        out["action"] = {"dtype": "float32", "shape": [a * ACTION_DIM_PER_ARM], "names": [f"d{n}" for n in pose]}
        out["next.reward"] = {"dtype": "float32", "shape": [1], "names": None}
        out["next.done"] = {"dtype": "bool", "shape": [1], "names": None}
        out.update(fmt.DEFAULT_FEATURES)
        return out


class _RollingParquet:
    """Episodes appended to ``data/chunk-XXX/file-XXX.parquet`` (one row group each), a new file
    once the current one holds ``limit_mb``."""

    def __init__(self, root: Path, template: str, limit_mb: float, chunks_size: int):
        self.root, self.template, self.limit_mb, self.chunks_size = root, template, limit_mb, chunks_size
        self.index = (0, 0)
        self.path: Optional[Path] = None
        self.writer: Optional[pq.ParquetWriter] = None

    def write(self, table: pa.Table) -> tuple:
        if self.writer is not None and self.path.stat().st_size >= self.limit_mb * 1e6:
            self.close()
            self.index = fmt.next_chunk_file(*self.index, self.chunks_size)
        if self.writer is None:
            self.path = self.root / self.template.format(chunk_index=self.index[0], file_index=self.index[1])
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(self.path, table.schema)
        self.writer.write_table(table)
        return self.index

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


class _RollingVideo:
    """One camera's episodes appended to ``videos/<feature>/chunk-XXX/file-XXX.mp4``, a new file
    once the current one holds ``limit_mb``."""

    def __init__(self, root: Path, feature: str, fps: int, hw: tuple, options: VideoOptions, limit_mb: float,
                 chunks_size: int):
        self.root, self.feature, self.fps, self.hw = root, feature, fps, tuple(hw)
        self.options, self.limit_mb, self.chunks_size = options, limit_mb, chunks_size
        self.index = (0, 0)
        self.file: Optional[VideoFileWriter] = None
        self.first_path = self._path()

    def _path(self) -> Path:
        return self.root / fmt.VIDEO_PATH.format(video_key=self.feature, chunk_index=self.index[0],
                                                 file_index=self.index[1])

    def append(self, frames: np.ndarray) -> tuple:
        """-> (chunk_index, file_index, from_timestamp, to_timestamp) of these frames."""
        if self.file is not None and self.file.size_bytes() >= self.limit_mb * 1e6:
            self.close()
            self.index = fmt.next_chunk_file(*self.index, self.chunks_size)
        if self.file is None:
            self.file = VideoFileWriter(self._path(), self.fps, self.hw, self.options)
        start, stop = self.file.append(frames)
        return (*self.index, start, stop)

    def close(self) -> None:
        if self.file is not None:
            self.file.close()
            self.file = None


class _Stats:
    """``meta/stats.json``: per feature min, max, mean, std (per element; images per channel in
    [0, 1], shaped [3, 1, 1] as LeRobot keeps them) and count (frames)."""

    def __init__(self):
        self.acc: Dict[str, dict] = {}

    def _update(self, name: str, n: int, total, squares, low, high) -> None:
        a = self.acc.get(name)
        if a is None:
            self.acc[name] = {"n": n, "sum": total, "sq": squares, "min": low, "max": high}
            return
        a["n"] += n
        a["sum"] = a["sum"] + total
        a["sq"] = a["sq"] + squares
        a["min"] = np.minimum(a["min"], low)
        a["max"] = np.maximum(a["max"], high)

    def add(self, name: str, values: np.ndarray) -> None:
        x = np.asarray(values, np.float64)
        self._update(name, x.shape[0], x.sum(0), (x * x).sum(0), x.min(0), x.max(0))

    def add_images(self, name: str, frames: np.ndarray) -> None:
        x = np.asarray(frames, np.float64).reshape(-1, 3) / 255.0
        frames_n = int(np.shape(frames)[0])
        a = self.acc.get(name)
        self._update(name, x.shape[0], x.sum(0), (x * x).sum(0), x.min(0), x.max(0))
        self.acc[name]["frames"] = frames_n + (a["frames"] if a else 0)

    def to_json(self) -> dict:
        out = {}
        for name, a in self.acc.items():
            mean = a["sum"] / a["n"]
            std = np.sqrt(np.maximum(a["sq"] / a["n"] - mean * mean, 0.0))
            image = "frames" in a
            fix = (lambda v: np.asarray(v).reshape(3, 1, 1).tolist()) if image else (lambda v: np.asarray(v).tolist())
            out[name] = {"min": fix(a["min"]), "max": fix(a["max"]), "mean": fix(mean), "std": fix(std),
                         "count": [int(a["frames"] if image else a["n"])]}
            if not image and np.ndim(mean) == 0:
                out[name] = {k: (v if k == "count" else [v]) for k, v in out[name].items()}
        return out


def _arrow(values: np.ndarray) -> pa.Array:
    """[T, *shape] -> T rows of (nested) fixed-size lists; [T] -> a scalar column."""
    values = np.asarray(values)
    array = pa.array(np.ascontiguousarray(values).reshape(-1))
    for d in reversed(values.shape[1:]):
        array = pa.FixedSizeListArray.from_arrays(array, int(d))
    return array


def _episodes_table(rows: List[dict]) -> pa.Table:
    columns = {k: [r.get(k) for r in rows] for k in rows[0]}
    types = {"tasks": pa.list_(pa.string()), f"{fmt.EPISODE_METADATA_PREFIX}num_arms": pa.int32(),
             f"{fmt.EPISODE_METADATA_PREFIX}task": pa.string(), f"{fmt.EPISODE_METADATA_PREFIX}success": pa.bool_()}
    arrays = {}
    for k, v in columns.items():
        kind = types.get(k, pa.float64() if k.endswith("_timestamp") else pa.int64())
        arrays[k] = pa.array(v, kind)
    return pa.table(arrays)


def _tasks_table(tasks: Dict[str, int]) -> pa.Table:
    """``meta/tasks.parquet`` as pandas writes LeRobot's (the ``task`` column is the index)."""
    table = pa.table({"task_index": pa.array(list(tasks.values()), pa.int64()),
                      "task": pa.array(list(tasks), pa.string())})
    pandas_meta = {
        "index_columns": ["task"], "column_indexes": [],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
                     "metadata": None},
                    {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
                     "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
