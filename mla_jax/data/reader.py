"""Reading RLDS episodes from a TFDS directory: sharding, deterministic shuffling, stacking.

Each episode becomes one ``tf.data`` element whose steps are stacked along a leading T axis,
with only the step keys the dataset kind reads (others are dropped before decoding). TFDS
stores an episode's steps stacked, so all steps of one episode share a shape; a feature left
open-shaped by the dataset can still differ between episodes, which standardization checks.

A LeRobot dataset root (one with ``meta/info.json``) is read the same way through
``mla_jax.data.lerobot_reader`` (``open_builder``, ``episode_dataset``, ``dataset_fingerprint``
dispatch to it; see ``mla_jax.data.lerobot``).
"""
from __future__ import annotations

import json
import os
import pathlib
from typing import Iterable, Optional

import tensorflow as tf
import tensorflow_datasets as tfds

from mla_jax.data import lerobot_format
from mla_jax.data.errors import DataError

_MAX_STEPS = 1 << 20
_TFRECORD_FRAMING = 16  # bytes around each record: length (8), its CRC (4), the data's CRC (4)


def quiet_tensorflow() -> None:
    """TF stays on the host CPU (the accelerators belong to JAX) and keeps its logs short."""
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    try:
        tf.config.set_visible_devices([], "GPU")
    except RuntimeError:  # devices already initialized; nothing is placed on GPU by us anyway
        pass
    tf.get_logger().setLevel("ERROR")


def open_builder(path: str, dataset: str):
    """``tfds.builder_from_directory`` with an error naming the dataset and the directory.

    A LeRobot dataset root opens as a ``lerobot_reader.LeRobotDataset`` (its files checked),
    mapped by the registry entry of ``dataset``.
    """
    p = pathlib.Path(path)
    if lerobot_format.is_lerobot_dir(p) or ((p / "meta").is_dir() and not (p / "dataset_info.json").exists()):
        # hook: LeRobot datasets (mla_jax.data.lerobot); a meta/ folder without info.json is reported as such
        from mla_jax.data.lerobot_reader import LeRobotDataset
        from mla_jax.data.registry import get_spec

        return LeRobotDataset(p, dataset, get_spec(dataset))
    if not (p / "dataset_info.json").exists():
        raise DataError(f"no TFDS dataset at {path} (dataset_info.json missing)", dataset=dataset)
    check_shards(p, dataset)
    return tfds.builder_from_directory(str(p))


def check_shards(path, dataset: str) -> None:
    """Every shard ``dataset_info.json`` lists exists and none is shorter than it records.

    A TFRecord file holds its records' bytes (``numBytes``) plus 16 bytes of framing per record,
    so a shard cut short (a copy or a writer killed midway) is found here, before any is read;
    damage inside a record is caught by TFRecord's checksums when it is read (``numpy_episodes``).
    """
    p = pathlib.Path(path)
    try:
        info = json.loads((p / "dataset_info.json").read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise DataError(f"{p / 'dataset_info.json'} is unreadable: {error}", dataset=dataset) from None
    for split in info.get("splits", []):
        lengths = [int(n) for n in split.get("shardLengths", [])]
        if not lengths or info.get("fileFormat", "tfrecord") != "tfrecord":
            continue
        template = split.get("filepathTemplate", "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}")
        files = [p / template.replace("{DATASET}", info.get("name", dataset)).replace("{SPLIT}", split["name"])
                 .replace("{FILEFORMAT}", "tfrecord").replace("{SHARD_X_OF_Y}", f"{i:05d}-of-{len(lengths):05d}")
                 for i in range(len(lengths))]
        missing = [f.name for f in files if not f.is_file()]
        if missing:
            raise DataError(f"split {split['name']!r} is missing shard file(s) {missing} in {p}", dataset=dataset)
        if "numBytes" in split:
            expected = int(split["numBytes"]) + _TFRECORD_FRAMING * sum(lengths)
            found = sum(f.stat().st_size for f in files)
            if found < expected:
                raise DataError(f"split {split['name']!r}: its shard files in {p} hold {found} bytes, "
                                f"dataset_info.json records {expected}: truncated (copy or write cut short)",
                                dataset=dataset)


def dataset_fingerprint(path) -> str:
    """The statistics cache's hash of a dataset's files: ``normalization.dataset_fingerprint`` for a
    TFDS directory, ``lerobot_reader.fingerprint`` (every file under the root) for a LeRobot one."""
    if lerobot_format.is_lerobot_dir(path):  # hook: LeRobot datasets keep their files in subfolders
        from mla_jax.data.lerobot_reader import fingerprint

        return fingerprint(path)
    from mla_jax.data.normalization import dataset_fingerprint as tfds_fingerprint

    return tfds_fingerprint(path)


def shard_split(split: str, process_index: int, process_count: int) -> str:
    """This process's disjoint share of ``split`` (even split by episodes, remainder spread)."""
    if process_count < 1 or not 0 <= process_index < process_count:
        raise ValueError(f"process_index {process_index} not in [0, process_count={process_count})")
    if process_count == 1:
        return split
    return tfds.even_splits(split, n=process_count, drop_remainder=False)[process_index]


def episode_dataset(
    builder,
    split: str,
    *,
    keys: Iterable[str],
    seed: int,
    shuffle: bool,
    episode_shuffle_buffer: int = 64,
    repeat: bool = False,
    errors: Optional[list] = None,
) -> tf.data.Dataset:
    """Episodes as ``{'steps': {...stacked}, 'episode_metadata', 'episode_id'}``.

    Args:
      builder: a TFDS builder (``open_builder``); split: e.g. 'train' or a ``shard_split`` result.
      keys: step keys to keep ('observation/image', 'action', ...); missing ones are left out
        here and reported by standardization.
      seed: file and episode shuffling seed; shuffle: shuffle episodes (training).
      repeat: cycle forever (each pass reshuffled deterministically from the seed).
      errors: LeRobot datasets only: the ``DataError`` of an episode that fails to load is appended
        here before ``tf.data`` turns it into an ``OpError`` (callers re-raise it as is).
    """
    keys = tuple(keys)
    if _is_lerobot(builder):  # hook: LeRobot datasets (mla_jax.data.lerobot_reader)
        return builder.episode_dataset(split, keys=keys, seed=seed, shuffle=shuffle,
                                       episode_shuffle_buffer=episode_shuffle_buffer, repeat=repeat, errors=errors)
    step_features = builder.info.features["steps"].feature
    decoders = {"steps": _skip_unused(step_features, keys)}
    # Ordered datasets (the rig writes with disable_shuffling) may still be read shuffled here.
    read_config = tfds.ReadConfig(add_tfds_id=True, shuffle_seed=seed, try_autocache=False,
                                  enable_ordering_guard=False)
    ds = builder.as_dataset(split=split, shuffle_files=shuffle, read_config=read_config, decoders=decoders)
    if shuffle:
        ds = ds.shuffle(episode_shuffle_buffer, seed=seed, reshuffle_each_iteration=True)
    if repeat:
        ds = ds.repeat()

    def select(step):
        out = {}
        for key in keys:
            value = _get(step, key)
            if value is not None:
                _put(out, key, value)
        return out

    def stack(episode):
        meta = episode.get("episode_metadata", {})
        # select after batching: a map fused into a huge batch preallocates the whole batch
        return episode["steps"].batch(_MAX_STEPS).map(
            lambda steps: {"steps": select(steps), "episode_metadata": meta, "episode_id": episode["tfds_id"]})

    # flat_map over the nested steps dataset, not get_single_element inside a parallel map:
    # the latter blocks inter-op threads on the nested pipeline and can starve a small pool.
    return ds.flat_map(stack)


def _is_lerobot(builder) -> bool:
    from mla_jax.data.lerobot_reader import LeRobotDataset

    return isinstance(builder, LeRobotDataset)


def _skip_unused(features, keys):
    """A decoders tree that skips decoding image features no key asks for."""
    wanted = set(keys)
    out = {}
    for name, feature in features.items():
        if isinstance(feature, tfds.features.FeaturesDict):
            sub = _skip_unused(feature, [k.split("/", 1)[1] for k in wanted if k.startswith(name + "/")])
            if sub:
                out[name] = sub
        elif isinstance(feature, tfds.features.Image) and name not in wanted:
            out[name] = tfds.decode.SkipDecoding()
    return out


def _get(tree, key: str):
    node = tree
    for part in key.split("/"):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def _put(tree: dict, key: str, value) -> None:
    parts = key.split("/")
    for part in parts[:-1]:
        tree = tree.setdefault(part, {})
    tree[parts[-1]] = value


def numpy_episodes(ds: tf.data.Dataset, limit: Optional[int] = None, *, dataset: str = "?",
                   errors: Optional[list] = None):
    """Iterates an ``episode_dataset`` as numpy dicts (episode_id decoded to str).

    Damaged records (TFRecord checksum or length errors) raise a :class:`DataError` naming
    ``dataset`` and how many episodes had been read; nothing after them is read. ``errors``: the
    list given to ``episode_dataset``; a ``DataError`` found there is re-raised as is.
    """
    it = ds.as_numpy_iterator()
    i = 0
    while limit is None or i < limit:
        try:
            ep = next(it)
        except StopIteration:
            return
        except tf.errors.OpError as error:
            if errors:  # hook: a LeRobot episode's DataError, raised inside tf.data
                raise errors[0] from None
            if not isinstance(error, tf.errors.DataLossError):
                raise
            raise DataError(f"corrupted TFRecord data after {i} episode(s): "
                            f"{op_message(error)}", dataset=dataset) from None
        ep["episode_id"] = ep["episode_id"].decode() if isinstance(ep["episode_id"], bytes) else str(ep["episode_id"])
        yield ep
        i += 1


def op_message(error: tf.errors.OpError) -> str:
    """TF's message without its '{{function_node ...}}' prefix and op suffix."""
    text = error.message.split("}}")[-1].split("[Op:")[0]
    return " ".join(text.split()).strip(" '") or type(error).__name__
