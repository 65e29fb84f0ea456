"""A local LeRobot dataset's tables (v3.0, v2.1, v2.0): info, tasks, episodes, splits.

``LeRobotMeta`` reads and checks everything but the frames (``lerobot_reader`` reads those):
``meta/info.json`` and its ``codebase_version``, the tasks and episodes tables, episode counts
and lengths (v3.0: against the data files' rows too), and that every data and video file an
episode names exists; ``DataError`` naming the file, episode or column otherwise.
"""
from __future__ import annotations

import dataclasses
import json
import pathlib
import re
from typing import Any, Dict, List, Mapping, Optional, Tuple

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from mla_jax.data import lerobot_format as fmt
from mla_jax.data.errors import DataError


@dataclasses.dataclass(frozen=True)
class EpisodeRef:
    """Where one episode lives. ``data_file`` and video paths are relative to the dataset root;
    ``videos``: {video feature: (path, from_timestamp s)}; ``metadata``: the episodes table's
    ``episode_metadata/<k>`` columns (numpy scalars); ``from_index``/``to_index``: its global frame
    range (v3.0's ``dataset_from_index``/``dataset_to_index``; None when not recorded)."""

    index: int
    length: int
    tasks: Tuple[str, ...]
    data_file: str
    videos: Mapping[str, Tuple[str, float]]
    metadata: Mapping[str, Any]
    from_index: Optional[int] = None
    to_index: Optional[int] = None


class LeRobotMeta:
    """The tables of the LeRobot dataset at ``root`` (checked when constructed).

    ``info``: ``lerobot_format.LeRobotInfo``; ``tasks``: {task_index: text}; ``episodes``:
    ``EpisodeRef`` per episode, by index. ``dataset`` names it in errors.
    """

    def __init__(self, root, dataset: str):
        self.root = pathlib.Path(root)
        self.dataset = dataset
        self.info = fmt.load_info(self.root, dataset)
        self.tasks = self._load_tasks()
        self.episodes = self._load_episodes()
        self._position = {ep.index: i for i, ep in enumerate(self.episodes)}
        self._check()

    def episode(self, index: int) -> EpisodeRef:
        if index not in self._position:
            raise self._error("no such episode in the episodes table", episode=index)
        return self.episodes[self._position[index]]

    def _error(self, message: str, *, episode: Optional[int] = None, key: Optional[str] = None) -> DataError:
        return DataError(message, dataset=self.dataset, episode=None if episode is None else episode_id(episode),
                         key=key)

    def _read_parquet(self, rel: str, **kw) -> pa.Table:
        path = self.root / rel
        if not path.is_file():
            raise self._error(f"missing file {path}", key=rel)
        try:
            return pq.read_table(path, **kw)
        except (OSError, pa.ArrowException) as error:
            raise self._error(f"{path} is unreadable: {error}", key=rel) from None

    def _load_tasks(self) -> Dict[int, str]:
        if self.info.codebase_version == fmt.V3:
            table = self._read_parquet(fmt.TASKS_PARQUET)
            text = next((c for c in ("task", "__index_level_0__") if c in table.column_names), None)
            if text is None or "task_index" not in table.column_names:
                raise self._error(f"{fmt.TASKS_PARQUET} needs columns 'task' and 'task_index' "
                                  f"(has {table.column_names})", key=fmt.TASKS_PARQUET)
            return dict(zip((int(i) for i in table.column("task_index").to_pylist()),
                            (str(t) for t in table.column(text).to_pylist())))
        rows = self._read_jsonl(fmt.LEGACY_TASKS)
        try:
            return {int(r["task_index"]): str(r["task"]) for r in rows}
        except KeyError as error:
            raise self._error(f"{fmt.LEGACY_TASKS}: a line lacks {error}", key=fmt.LEGACY_TASKS) from None

    def _read_jsonl(self, rel: str) -> List[dict]:
        path = self.root / rel
        if not path.is_file():
            raise self._error(f"missing file {path}", key=rel)
        try:
            return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        except (OSError, json.JSONDecodeError) as error:
            raise self._error(f"{path} is unreadable: {error}", key=rel) from None

    def _load_episodes(self) -> Tuple[EpisodeRef, ...]:
        refs = self._episodes_v3() if self.info.codebase_version == fmt.V3 else self._episodes_v2()
        refs = sorted(refs, key=lambda r: r.index)
        seen = [r.index for r in refs]
        if len(set(seen)) != len(seen):
            raise self._error("the episodes table lists an episode twice", key="episode_index")
        return tuple(refs)

    def _episodes_v3(self) -> List[EpisodeRef]:
        files = sorted((self.root / fmt.EPISODES_DIR).glob("chunk-*/file-*.parquet"))
        if not files:
            raise self._error(f"missing files {self.root / fmt.EPISODES_DIR}/chunk-*/file-*.parquet",
                              key=fmt.EPISODES_DIR)
        refs = []
        for f in files:
            rel = str(f.relative_to(self.root))
            names = _schema_names(f)
            table = self._read_parquet(rel, columns=[n for n in names if not n.startswith("stats/")] or None)
            cols = table.to_pydict()
            for need in ("episode_index", "length", "data/chunk_index", "data/file_index"):
                if need not in cols:
                    raise self._error(f"{rel} has no column {need!r}", key=need)
            for row in range(table.num_rows):
                value = {k: v[row] for k, v in cols.items()}
                e = int(value["episode_index"])
                data = self.info.data_path.format(chunk_index=int(value["data/chunk_index"]),
                                                  file_index=int(value["data/file_index"]))
                videos = {}
                for key in self.info.video_keys:
                    c, i, t = (value.get(f"videos/{key}/{x}") for x in ("chunk_index", "file_index", "from_timestamp"))
                    if c is not None and i is not None and t is not None and self.info.video_path:
                        path = self.info.video_path.format(video_key=key, chunk_index=int(c), file_index=int(i))
                        videos[key] = (path, float(t))
                refs.append(EpisodeRef(
                    index=e, length=int(value["length"]), tasks=tuple(value.get("tasks") or ()), data_file=data,
                    videos=videos, metadata=self._metadata(value, cols, table.schema, e),
                    from_index=_opt_int(value.get("dataset_from_index")),
                    to_index=_opt_int(value.get("dataset_to_index"))))
        return refs

    def _metadata(self, value: dict, cols: dict, schema: pa.Schema, e: int) -> dict:
        out = {}
        for name in cols:
            if not name.startswith(fmt.EPISODE_METADATA_PREFIX):
                continue
            if value[name] is None:
                raise self._error("episode metadata is null", episode=e, key=name)
            kind = schema.field(name).type
            out[name[len(fmt.EPISODE_METADATA_PREFIX):]] = (
                str(value[name]).encode() if pa.types.is_string(kind) or pa.types.is_large_string(kind)
                else np.asarray(value[name], kind.to_pandas_dtype())[()])
        return out

    def _episodes_v2(self) -> List[EpisodeRef]:
        refs = []
        for row in self._read_jsonl(fmt.LEGACY_EPISODES):
            try:
                e, length = int(row["episode_index"]), int(row["length"])
            except KeyError as error:
                raise self._error(f"{fmt.LEGACY_EPISODES}: a line lacks {error}", key=fmt.LEGACY_EPISODES) from None
            chunk = e // self.info.chunks_size
            names = dict(episode_chunk=chunk, chunk_index=chunk, episode_index=e, file_index=e)
            videos = {key: (self.info.video_path.format(video_key=key, **names), 0.0)
                      for key in self.info.video_keys if self.info.video_path}
            refs.append(EpisodeRef(index=e, length=length, tasks=tuple(row.get("tasks") or ()),
                                   data_file=self.info.data_path.format(**names), videos=videos, metadata={}))
        return refs

    def _check(self) -> None:
        if self.info.total_episodes and self.info.total_episodes != len(self.episodes):
            raise self._error(f"{fmt.INFO_PATH} says total_episodes={self.info.total_episodes}, the episodes table "
                              f"lists {len(self.episodes)}", key="total_episodes")
        for ep in self.episodes:
            if ep.length <= 0:
                raise self._error(f"the episodes table gives length {ep.length}", episode=ep.index, key="length")
            if ep.from_index is not None and ep.to_index is not None and ep.to_index - ep.from_index != ep.length:
                raise self._error(f"the episodes table disagrees with itself: length {ep.length}, dataset_from_index "
                                  f"{ep.from_index}, dataset_to_index {ep.to_index}", episode=ep.index, key="length")
        keys = {tuple(sorted(ep.metadata)) for ep in self.episodes}
        if len(keys) > 1:
            raise self._error(f"episodes carry different episode_metadata columns: {sorted(keys)}",
                              key=fmt.EPISODE_METADATA_PREFIX)
        named = {}
        for ep in self.episodes:
            named.setdefault(ep.data_file, ep.index)
            for path, _ in ep.videos.values():
                named.setdefault(path, ep.index)
        for rel, e in named.items():
            if not (self.root / rel).is_file():
                raise self._error(f"missing file {self.root / rel}", episode=e, key=rel)
        if self.info.codebase_version == fmt.V3:
            self._check_v3_rows()

    def _check_v3_rows(self) -> None:
        """Each data file's rows per episode equal the lengths the episodes table gives."""
        by_file: Dict[str, List[EpisodeRef]] = {}
        for ep in self.episodes:
            by_file.setdefault(ep.data_file, []).append(ep)
        for rel, eps in by_file.items():
            if "episode_index" not in _schema_names(self.root / rel):
                raise self._error(f"{self.root / rel} has no column 'episode_index'", episode=eps[0].index,
                                  key="episode_index")
            table = self._read_parquet(rel, columns=["episode_index"])
            found, counts = np.unique(table.column("episode_index").to_numpy(), return_counts=True)
            rows = dict(zip(found.tolist(), counts.tolist()))
            for ep in eps:
                if rows.get(ep.index, 0) != ep.length:
                    raise self._error(f"episode lengths disagree: the episodes table gives {ep.length} frames, "
                                      f"{self.root / rel} holds {rows.get(ep.index, 0)} rows of this episode",
                                      episode=ep.index, key="length")

    # ------------------------------------------------------------------ splits
    def split_indices(self, split) -> List[int]:
        """The episode indices of a TFDS-style split ('train', 'train[:90%]', 'train[10:20]', or a
        ``tfds.even_splits`` entry), in stored order. Named splits are ``meta/info.json``'s
        ``splits`` (episode ranges 'start:stop')."""
        if not isinstance(split, str) and all(hasattr(split, a) for a in ("split", "index", "count")):
            # a tfds.even_splits(...) entry (reader.shard_split over processes)
            base = self.split_indices(split.split)
            per, rem = divmod(len(base), int(split.count))
            rem = 0 if getattr(split, "drop_remainder", False) else rem
            start = split.index * per + min(split.index, rem)
            return base[start:start + per + (1 if split.index < rem else 0)]
        m = re.fullmatch(r"\s*([\w-]+)\s*(?:\[(.*)\])?\s*", str(split))
        if m is None or m.group(1) not in self.info.splits:
            raise self._error(f"no split {str(split)!r} (has {sorted(self.info.splits)})", key="splits")
        bounds = str(self.info.splits[m.group(1)]).split(":")
        try:
            lo, hi = int(bounds[0]), int(bounds[1])
        except (IndexError, ValueError):
            raise self._error(f"split {m.group(1)!r} is {self.info.splits[m.group(1)]!r}, not 'start:stop'",
                              key="splits") from None
        chosen = [ep.index for ep in self.episodes if lo <= ep.index < hi]
        if m.group(2) is None:
            return chosen
        parts = m.group(2).split(":")
        if len(parts) != 2:
            raise self._error(f"split {str(split)!r}: only [start:stop] slices are supported", key="splits")
        a, b = (_bound(p, len(chosen), split, self) for p in parts)
        return chosen[a:b]


def episode_id(index: int) -> str:
    """An episode's id in errors and raw episodes: 'episode_000003'."""
    return f"episode_{int(index):06d}"


def _schema_names(path: pathlib.Path) -> List[str]:
    try:
        return pq.read_schema(path).names
    except (OSError, pa.ArrowException):
        return []  # unreadable: reading it reports why


def _bound(text: str, n: int, split, ds: LeRobotMeta) -> Optional[int]:
    text = text.strip()
    if not text:
        return None
    try:
        return int(round(float(text[:-1]) * n / 100.0)) if text.endswith("%") else int(text)
    except ValueError:
        raise ds._error(f"split {str(split)!r}: bad slice bound {text!r}", key="splits") from None


def _opt_int(value) -> Optional[int]:
    return None if value is None else int(value)
