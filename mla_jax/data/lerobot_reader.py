"""Reading a local LeRobot dataset's frames (v3.0, v2.1, v2.0) the way ``reader`` reads TFDS.

``LeRobotDataset`` plays the TFDS builder's part for ``reader.open_builder`` /
``reader.episode_dataset``: its ``episode_dataset`` gives the same elements
(``{'steps': {step key: [T, ...]}, 'episode_metadata': {...}, 'episode_id'}``), so
``standardize`` and ``samples`` read a LeRobot dataset as they read RLDS. Which LeRobot feature
feeds which step key: ``lerobot_format.feature_name`` (user documentation:
``mla_jax.data.lerobot``).

Checked when opened: the tables (``lerobot_meta.LeRobotMeta``) and, for the step keys asked
for, that their features exist. Checked when an episode is read (``DataError`` naming the file,
episode or feature): its data rows (v2.x: their count), its columns, its video frames. A
``DataError`` raised inside ``tf.data`` reaches the caller only as an ``OpError``; it is also
appended to the ``errors`` list given to ``episode_dataset`` so that the pipeline can re-raise
it as is.
"""
from __future__ import annotations

import dataclasses
import hashlib
import io
import pathlib
from typing import List, Optional, Sequence, Tuple

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from mla_jax.data import lerobot_format as fmt
from mla_jax.data.errors import DataError
from mla_jax.data.reader import _get, _put  # 'a/b' keys in nested step dicts, as the TFDS path builds them
from mla_jax.data.lerobot_meta import EpisodeRef, LeRobotMeta, episode_id
from mla_jax.data.lerobot_video import VideoDecodeError, decode_frames

__all__ = ["EpisodeRef", "LeRobotDataset", "episode_id", "fingerprint"]


@dataclasses.dataclass(frozen=True)
class _Item:
    """One step key to read: ``kind`` 'numeric' | 'image' (embedded bytes) | 'video' | 'text'
    (the frame's task); ``shape``: per frame."""

    key: str
    feature: str
    kind: str
    dtype: np.dtype
    shape: Tuple[int, ...]


class LeRobotDataset(LeRobotMeta):
    """A LeRobot dataset root opened for the pipeline (the TFDS builder's role): its tables
    (``LeRobotMeta``: ``info``, ``tasks``, ``episodes``, ``split_indices``) and its frames.

    Args:
      root: the directory holding ``meta/info.json``.
      dataset: its name in our registry (error messages; ``mla_rig_<task>`` for the rig's export).
      spec: its ``registry.DatasetSpec`` (kind and keys); None reads features by the plain rule.
    """

    def __init__(self, root, dataset: str, spec=None):
        super().__init__(root, dataset)
        self.spec = spec

    def plan(self, keys: Sequence[str]) -> Tuple[_Item, ...]:
        """The features behind RLDS step keys; a missing feature raises unless the dataset kind
        treats that key as optional (the rig's object poses, another dataset's depth)."""
        kind = self.spec.kind if self.spec is not None else ""
        language = self.spec.language_key if self.spec is not None else "language_instruction"
        items = []
        for key in keys:
            if key == language:
                items.append(_Item(key, "", "text", np.dtype(object), ()))
                continue
            name = fmt.feature_name(key, kind)
            if name not in self.info.features:
                if key in _optional_keys(self.spec):
                    continue
                raise self._error(self._missing_message(key, name), key=name)
            dtype = self.info.dtype(name)
            if dtype == "string":
                raise self._error(f"feature {name!r} is a string, not an array", key=name)
            shape = self.info.shape(name)
            if dtype == "video":
                missing = [ep.index for ep in self.episodes if name not in ep.videos]
                if missing:
                    raise self._error(f"the episodes table has no videos/{name}/chunk_index, file_index and "
                                      f"from_timestamp for this episode", episode=missing[0], key=name)
            items.append(_Item(key, name, "video" if dtype == "video" else "image" if dtype == "image" else "numeric",
                               fmt.numpy_dtype(dtype), shape))
        return tuple(items)

    def _missing_message(self, key: str, name: str) -> str:
        features = sorted(self.info.features)
        if key == "observation/wrist_image" and self.spec is not None and self.spec.kind == "mla_rig":
            return (f"the model reads the wrist camera ('wrist_image' in model.modalities) but this dataset was "
                    f"recorded without one (no feature {name!r} in {fmt.INFO_PATH}); regenerate it with "
                    f"`python -m mla_jax.sim.make_demos --wrist-camera --format lerobot`")
        return (f"missing feature {name!r} (read for step key {key!r}; {fmt.INFO_PATH} has {features}); name the "
                f"dataset's features in its mla_jax.data.registry entry (registry.lerobot_spec)")

    def read_episode(self, index: int, items: Sequence[_Item]) -> dict:
        """One episode as the TFDS reader gives it (numpy): ``steps`` (step key -> [T, ...]),
        ``episode_metadata`` ({'episode_index', the table's episode_metadata/*}), ``episode_id``."""
        ep = self.episode(index)
        table = self._rows(ep, [it.feature for it in items if it.kind in ("numeric", "image")])
        steps: dict = {}
        for it in items:
            if it.kind == "numeric":
                value = self._numeric(table, it, ep)
            elif it.kind == "image":
                value = self._images(table.column(it.feature), it, ep)
            elif it.kind == "video":
                value = self._video(it, ep, self._timestamps(table, ep))
            else:
                value = self._task_text(table, ep)
            _put(steps, it.key, value)
        meta = {"episode_index": np.int64(ep.index), **ep.metadata}
        return {"steps": steps, "episode_metadata": meta, "episode_id": episode_id(ep.index)}

    def _rows(self, ep: EpisodeRef, features: Sequence[str]) -> pa.Table:
        """The episode's data rows with the columns asked for (+ timestamp, task_index, episode_index)."""
        path = self.root / ep.data_file
        extra = ["timestamp", "frame_index", "task_index", "episode_index"]
        try:
            pf = pq.ParquetFile(path)
            names = pf.schema_arrow.names
            absent = [f for f in features if f not in names]
            if absent:
                raise self._error(f"{path} has no column {absent[0]!r} (has {names})", episode=ep.index, key=absent[0])
            columns = list(dict.fromkeys(list(features) + [c for c in extra if c in names]))
            if self.info.codebase_version == fmt.V3:
                table = pf.read_row_groups(_row_groups(pf, ep.index), columns=columns)
                if "episode_index" not in names:
                    raise self._error(f"{path} has no column 'episode_index'", episode=ep.index, key="episode_index")
                table = table.filter(pa.array(table.column("episode_index").to_numpy() == ep.index))
            else:
                table = pf.read(columns=columns)
        except (OSError, pa.ArrowException) as error:
            raise self._error(f"{path} is unreadable: {error}", episode=ep.index, key=ep.data_file) from None
        if table.num_rows != ep.length:
            raise self._error(f"episode lengths disagree: the episodes table gives {ep.length} frames, {path} holds "
                              f"{table.num_rows} rows of this episode", episode=ep.index, key="length")
        if "episode_index" in table.column_names and (table.column("episode_index").to_numpy() != ep.index).any():
            raise self._error(f"{path} holds rows of another episode", episode=ep.index, key="episode_index")
        return table

    def _numeric(self, table: pa.Table, it: _Item, ep: EpisodeRef) -> np.ndarray:
        array = table.column(it.feature).combine_chunks()
        while True:
            if array.null_count:
                raise self._error(f"null values in {self.root / ep.data_file}", episode=ep.index, key=it.feature)
            if not (pa.types.is_list(array.type) or pa.types.is_large_list(array.type)
                    or pa.types.is_fixed_size_list(array.type)):
                break
            array = array.flatten()
        flat = array.to_numpy(zero_copy_only=False)
        per_frame = int(np.prod(it.shape)) if it.shape else 1
        if flat.size != ep.length * per_frame:
            raise self._error(f"{self.root / ep.data_file}: {flat.size} values for {ep.length} frames, but "
                              f"{fmt.INFO_PATH} gives shape {list(it.shape)} per frame", episode=ep.index,
                              key=it.feature)
        return flat.reshape((ep.length,) + (it.shape or (1,))).astype(it.dtype, copy=False)

    def _images(self, column, it: _Item, ep: EpisodeRef) -> np.ndarray:
        """Embedded images ({bytes, path} structs of PNG/JPEG; a null ``bytes`` reads ``path``)."""
        from PIL import Image

        array = column.combine_chunks()
        blobs = array.field("bytes").to_pylist() if pa.types.is_struct(array.type) else array.to_pylist()
        paths = array.field("path").to_pylist() if pa.types.is_struct(array.type) else [None] * len(blobs)
        frames = []
        for t, (blob, path) in enumerate(zip(blobs, paths)):
            try:
                source = io.BytesIO(blob) if blob is not None else (self.root / str(path))
                with Image.open(source) as img:
                    frames.append(np.asarray(img.convert("RGB"), np.uint8))
            except (OSError, ValueError, TypeError) as error:
                raise self._error(f"frame {t}: undecodable image in {self.root / ep.data_file}: {error}",
                                  episode=ep.index, key=it.feature) from None
        if len({f.shape for f in frames}) != 1:
            raise self._error(f"image sizes differ between frames ({sorted({f.shape for f in frames})})",
                              episode=ep.index, key=it.feature)
        return self._check_hw(np.stack(frames), it, ep)

    def _timestamps(self, table: pa.Table, ep: EpisodeRef) -> np.ndarray:
        """Each frame's time from the episode's start, s: f64[T]."""
        if "timestamp" in table.column_names:
            return table.column("timestamp").to_numpy().astype(np.float64)
        if "frame_index" in table.column_names:
            return table.column("frame_index").to_numpy().astype(np.float64) / self.info.fps
        return np.arange(ep.length, dtype=np.float64) / self.info.fps

    def _video(self, it: _Item, ep: EpisodeRef, timestamps: np.ndarray) -> np.ndarray:
        rel, start = ep.videos[it.feature]
        try:
            frames = decode_frames(self.root / rel, start + timestamps, fps=self.info.fps)
        except VideoDecodeError as error:
            raise self._error(f"undecodable video: {error}", episode=ep.index, key=it.feature) from None
        return self._check_hw(frames, it, ep)

    def _check_hw(self, frames: np.ndarray, it: _Item, ep: EpisodeRef) -> np.ndarray:
        hw = it.shape[:2] if it.shape[-1:] == (3,) else it.shape[1:3]
        if len(hw) == 2 and tuple(frames.shape[1:3]) != tuple(hw):
            raise self._error(f"frames are {frames.shape[1]}x{frames.shape[2]}, {fmt.INFO_PATH} gives shape "
                              f"{list(it.shape)}", episode=ep.index, key=it.feature)
        return frames

    def _task_text(self, table: pa.Table, ep: EpisodeRef) -> np.ndarray:
        """Each frame's task (the language instruction): bytes[T] (object array)."""
        if "task_index" in table.column_names:
            texts = []
            for i in table.column("task_index").to_numpy():
                if int(i) not in self.tasks:
                    raise self._error(f"task_index {int(i)} is not in the tasks table", episode=ep.index,
                                      key="task_index")
                texts.append(self.tasks[int(i)].encode())
            return np.asarray(texts, object)
        if not ep.tasks:
            raise self._error("no task text: neither a task_index column nor the episode's tasks", episode=ep.index,
                              key="task_index")
        return np.asarray([ep.tasks[0].encode()] * ep.length, object)

    # ------------------------------------------------------------------ tf.data
    def episode_dataset(self, split, *, keys: Sequence[str], seed: int, shuffle: bool, episode_shuffle_buffer: int = 64,
                        repeat: bool = False, errors: Optional[list] = None):
        """Episodes as ``reader.episode_dataset`` gives them (one ``tf.data`` element each).

        shuffle: the split's episodes in a seeded order reshuffled each pass (all of them: the
        shuffle holds indices only, so ``episode_shuffle_buffer`` is not needed); repeat: cycle.
        errors: a list the ``DataError`` of a failing episode is appended to before ``tf.data``
        turns it into an ``OpError``.
        """
        import tensorflow as tf

        items = self.plan(keys)
        indices = np.asarray(self.split_indices(split), np.int64)
        meta_keys = ["episode_index"] + sorted(self.episodes[0].metadata) if self.episodes else ["episode_index"]
        meta_types = [tf.int64] + [tf.string if isinstance(self.episodes[0].metadata[k], bytes)
                                   else tf.as_dtype(np.asarray(self.episodes[0].metadata[k]).dtype)
                                   for k in meta_keys[1:]]
        tout = [tf.string if it.kind == "text" else tf.as_dtype(it.dtype) for it in items] + meta_types + [tf.string]

        def load(i):
            try:
                ep = self.read_episode(int(i), items)
            except DataError as error:
                if errors is not None:
                    errors.append(error)
                raise
            steps = ep["steps"]
            return ([np.asarray(_get(steps, it.key), object if it.kind == "text" else it.dtype) for it in items]
                    + [np.asarray(ep["episode_metadata"][k], object if t == tf.string else t.as_numpy_dtype)
                       for k, t in zip(meta_keys, meta_types)] + [np.asarray(ep["episode_id"].encode(), object)])

        def element(i):
            values = tf.numpy_function(load, [i], tout, stateful=False)
            steps: dict = {}
            for it, v in zip(items, values):
                v.set_shape(_static_shape(it))
                _put(steps, it.key, v)
            meta = {}
            for k, v in zip(meta_keys, values[len(items):-1]):
                v.set_shape(())
                meta[k] = v
            values[-1].set_shape(())
            return {"steps": steps, "episode_metadata": meta, "episode_id": values[-1]}

        ds = tf.data.Dataset.from_tensor_slices(indices)
        if shuffle:
            ds = ds.shuffle(max(len(indices), 1), seed=seed, reshuffle_each_iteration=True)
        if repeat:
            ds = ds.repeat()
        return ds.map(element, num_parallel_calls=tf.data.AUTOTUNE, deterministic=True)


def fingerprint(root) -> str:
    """A cheap hash of a LeRobot dataset's files (names, sizes, modification times, and
    ``meta/info.json``'s bytes), the statistics cache's guard against a rewritten dataset."""
    root = pathlib.Path(root)
    h = hashlib.sha256()
    for f in sorted(p for p in root.rglob("*") if p.is_file()):
        st = f.stat()
        h.update(f"{f.relative_to(root)}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    info = root / fmt.INFO_PATH
    if info.is_file():
        h.update(hashlib.sha256(info.read_bytes()).digest())
    return h.hexdigest()[:16]


def _optional_keys(spec) -> set:
    """Step keys that standardization reads only when present (so a missing feature is no error)."""
    if spec is None:
        return set()
    if spec.kind == "mla_rig":
        return {"observation/object_pose"}
    return {f"observation/{spec.depth_key}"} if spec.depth_key else set()


def _static_shape(it: _Item) -> tuple:
    if it.kind in ("image", "video"):
        hw = it.shape[:2] if it.shape[-1:] == (3,) else (None, None)
        return (None, *hw, 3)
    if it.kind == "text":
        return (None,)
    return (None,) + (it.shape or (1,))


def _row_groups(pf: pq.ParquetFile, episode: int) -> List[int]:
    """Row groups whose episode_index statistics may hold ``episode`` (all when unknown)."""
    md = pf.metadata
    try:
        col = pf.schema_arrow.get_field_index("episode_index")
    except KeyError:
        col = -1
    groups = []
    for g in range(md.num_row_groups):
        stats = md.row_group(g).column(col).statistics if col >= 0 else None
        if stats is None or not stats.has_min_max or stats.min <= episode <= stats.max:
            groups.append(g)
    return groups
