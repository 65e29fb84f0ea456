"""The public entry points: ``make_dataset`` (an iterator of ``mla_jax.types.Batch``) and
``dataset_statistics`` (normalization bounds per dataset, cached).

Per dataset: TFDS episodes (this process's shard, shuffled from the seed) -> one
``tf.numpy_function`` per episode that standardizes it, finds keyframes, builds its samples
(``samples.episode_samples``) -> image resizing in the TF graph -> unbatch to samples. The
datasets are then mixed by weight, shuffled, batched and prefetched; the last step on the
Python side tokenizes the instructions and packs numpy ``Batch`` objects.
"""
from __future__ import annotations

import json
import logging
import pathlib
from typing import Dict, Iterator, List, Optional

import numpy as np
import tensorflow as tf

from mla_jax.data import mixtures, reader
from mla_jax.data import standardize as std
from mla_jax.data.config import DataConfig, DatasetConfig
from mla_jax.data.errors import DataError
from mla_jax.data.normalization import (MIN_RANGE, STATE_MARGIN, Bounds, DatasetStatistics, cache_key,
                                        default_cache_dir, load_stats, read_cached, write_cached)
from mla_jax.data.registry import get_spec
from mla_jax.data.samples import STAGES, SampleOptions, anchors_and_actions, episode_samples, sample_keys
from mla_jax.data.text import tokenize_instructions
from mla_jax.types import ACTION_DIM_PER_ARM, MODALITY, TACTILE_DIM_PER_ARM, Batch, FutureTargets, Observation

log = logging.getLogger(__name__)

_DTYPES = {
    "image": tf.uint8, "wrist_image": tf.uint8, "future_image": tf.uint8, "future_foreground": tf.bool,
    "instruction": tf.string, "image_present": tf.bool, "wrist_image_present": tf.bool, "state_present": tf.bool,
    "point_cloud_present": tf.bool, "tactile_present": tf.bool, "action_mask": tf.bool, "future_present": tf.bool,
}


def resolve_sources(ds_cfg: DatasetConfig):
    """(spec, action_source, anchors) of a dataset config, defaults from the registry."""
    spec = get_spec(ds_cfg.name)
    source = ds_cfg.action_source or spec.default_action_source
    anchors = ds_cfg.anchors or ("keyframes" if source == "keyframe" else "all")
    return spec, source, anchors


def resolve_keyframes(config: DataConfig, ds_cfg: DatasetConfig):
    """The keyframe rule of one dataset: ``config.keyframes`` with mode None replaced by the
    registry's ``default_keyframe_mode`` ('rig' for the rig's datasets)."""
    return config.keyframes.resolved(get_spec(ds_cfg.name).default_keyframe_mode)


def _stats_transform(config: DataConfig, ds_cfg: DatasetConfig) -> dict:
    spec, source, anchors = resolve_sources(ds_cfg)
    return {"name": ds_cfg.name, "kind": spec.kind, "action_source": source, "anchors": anchors,
            "rotation": config.rotation, "keyframes": resolve_keyframes(config, ds_cfg).cache_dict(),
            "state_bounds": f"minmax+{STATE_MARGIN:g} over every frame", "min_range": MIN_RANGE,
            "privileged_state": bool(config.privileged_state), "action_bounds": action_bounds_rule(config, spec)}


def action_bounds_rule(config: DataConfig, spec) -> str:
    """The action normalization rule for one dataset: the config's, or the registry default."""
    return config.action_bounds or spec.default_action_bounds


def _standardize(raw, name, spec, privileged: bool):
    ep = std.standardize(raw, name, spec)
    return std.with_privileged_state(ep) if privileged else ep


def dataset_statistics(
    config: DataConfig, *, split: str = "train", recompute: bool = False
) -> Dict[str, DatasetStatistics]:
    """Normalization bounds of the actions and states the model sees, per dataset.

    Actions: q01/q99 (or min/max, ``DataConfig.action_bounds``) of the (transformed) action chunks'
    first actions. States: min/max over
    every frame widened by ``normalization.STATE_MARGIN`` (see ``mla_jax.data.normalization``).

    Computed over the whole ``split`` (all processes agree) and cached as JSON under
    ``config.stats_cache_dir``, keyed by dataset path, TFDS version, transform config and the
    dataset files' fingerprint (``reader.dataset_fingerprint``: a dataset regenerated at
    the same path is recomputed).
    """
    if config.statistics_file:
        return statistics_from_file(config.statistics_file, [d.name for d in config.datasets])
    reader.quiet_tensorflow()
    cache_dir = pathlib.Path(config.stats_cache_dir) if config.stats_cache_dir else default_cache_dir()
    out = {}
    for ds_cfg in config.datasets:
        builder = reader.open_builder(ds_cfg.path, ds_cfg.name)
        key = cache_key(ds_cfg.path, str(builder.info.version), {"split": split, **_stats_transform(config, ds_cfg)},
                        fingerprint=reader.dataset_fingerprint(ds_cfg.path))  # TFDS or LeRobot files
        cached = None if recompute else read_cached(cache_dir, ds_cfg.name, key)
        if cached is None:
            cached = _compute_statistics(config, ds_cfg, builder, split, key)
            write_cached(cache_dir, ds_cfg.name, cached)
        out[ds_cfg.name] = cached
    return out


def statistics_from_file(path, names: List[str]) -> Dict[str, DatasetStatistics]:
    """``{name: statistics}`` for the datasets ``names`` from a statistics file (see
    ``normalization.load_stats``); a file with one entry serves a single configured dataset
    whatever its name (openpi's files name none)."""
    found = load_stats(path)
    if len(found) == 1 and len(names) == 1:
        return {names[0]: next(iter(found.values()))}
    missing = [n for n in names if n not in found]
    if missing:
        raise DataError(f"statistics file {path} has no entry for {missing} (it has {sorted(found)})",
                        dataset=",".join(missing))
    return {n: found[n] for n in names}


def _compute_statistics(config, ds_cfg, builder, split, key) -> DatasetStatistics:
    spec, source, anchors = resolve_sources(ds_cfg)
    _check_split(builder, split, ds_cfg.name)
    opts = SampleOptions(stage="pretrain", image_size=1, num_points=1, num_arms=2, action_horizon=1,
                         action_source=source, anchors=anchors, rotation=config.rotation,
                         keyframes=resolve_keyframes(config, ds_cfg))
    failures: List[DataError] = []  # a LeRobot episode's load error, raised inside tf.data (reader.episode_dataset)
    ds = reader.episode_dataset(builder, split, keys=std.step_keys(spec), seed=0, shuffle=False, errors=failures)
    acts: List[np.ndarray] = []
    states: List[np.ndarray] = []
    episodes = 0
    skipped = 0
    for raw in reader.numpy_episodes(ds, dataset=ds_cfg.name, errors=failures):
        try:
            ep = _standardize(raw, ds_cfg.name, spec, config.privileged_state)
        except DataError as e:
            if not config.skip_bad_episodes:
                raise
            skipped += 1
            log.warning("statistics: skipped bad episode %d of dataset %r: %s", skipped, ds_cfg.name, e)
            continue
        _, actions, mask, _ = anchors_and_actions(ep, opts)
        acts.append(actions[:, 0][mask[:, 0]])
        if ep.state is not None:
            # Every frame, not only the anchors: the closed-loop policy is queried at every step.
            states.append(ep.state)
        episodes += 1
    if not acts or sum(len(a) for a in acts) == 0:
        raise DataError(f"no actions in split {split!r} to compute statistics from", dataset=ds_cfg.name)
    actions = np.concatenate(acts)
    return DatasetStatistics(
        action=Bounds.from_samples(actions, rule=action_bounds_rule(config, spec), margin=0.0),
        state=Bounds.from_samples(np.concatenate(states), rule="minmax", margin=STATE_MARGIN) if states else None,
        num_transitions=int(actions.shape[0]), num_episodes=episodes, cache_key=key,
    )


def _check_split(builder, split: str, dataset: str) -> None:
    base = split.split("[")[0]
    if base not in builder.info.splits:
        raise DataError(f"no split {base!r} (has {sorted(builder.info.splits)})", dataset=dataset)


def make_dataset(
    config: DataConfig,
    *,
    split: str,
    batch_size: int,
    seed: int,
    text_tokenizer,
    image_size: int,
    num_points: int,
    num_arms: int,
    action_horizon: int,
    state_dim: Optional[int] = None,
    wrist_image: bool = False,
    stage: str,
    process_index: Optional[int] = None,
    process_count: Optional[int] = None,
    statistics: Optional[Dict[str, DatasetStatistics]] = None,
    shuffle: Optional[bool] = None,
    repeat: Optional[bool] = None,
) -> Iterator[Batch]:
    """An iterator of ``Batch`` (numpy leaves) for one process.

    Args:
      config: datasets with weights and shared transforms.
      split: TFDS split ('train', 'val', 'train[:90%]', ...), sharded over processes by episode.
      batch_size: per-process batch size (incomplete last batches are dropped).
      seed: every shuffle and the mixture sampling derive from it (same seed, same batches).
      text_tokenizer: an object with ``batch_encode(instructions, max_len)``.
      image_size, num_points, num_arms, action_horizon: the model's shapes.
      wrist_image: the model reads the wrist camera: the rig's datasets must have recorded it
        (``make_demos --wrist-camera``); others feed it absent. Without it the batches carry a
        ``[B, 1, 1, 3]`` absent placeholder.
      stage: 'pretrain' (image + language + state; point cloud and tactile absent), 'sft'
        (all modalities the dataset has), 'post' (sft + next-keyframe ``FutureTargets``).
      process_index, process_count: default ``jax.process_index()`` / ``jax.process_count()``.
      statistics: normalization statistics per dataset (e.g. from a checkpoint); default
        ``dataset_statistics(config)``.
      shuffle, repeat: default True for 'train' splits, False otherwise.
    """
    if stage not in STAGES:
        raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    reader.quiet_tensorflow()
    if process_index is None or process_count is None:
        import jax

        process_index = jax.process_index() if process_index is None else process_index
        process_count = jax.process_count() if process_count is None else process_count
    training = split.split("[")[0] == "train"
    shuffle = training if shuffle is None else shuffle
    repeat = training if repeat is None else repeat
    if statistics is None:
        statistics = dataset_statistics(config)
    missing = [d.name for d in config.datasets if d.name not in statistics]
    if missing:
        raise KeyError(f"normalization statistics missing for datasets {missing}")

    errors: List[BaseException] = []  # the first DataError raised inside tf.data, re-raised as is
    per_dataset = []
    for i, ds_cfg in enumerate(config.datasets):
        if ds_cfg.weight == 0:
            continue
        builder = reader.open_builder(ds_cfg.path, ds_cfg.name)
        _check_split(builder, split, ds_cfg.name)
        spec, source, anchors = resolve_sources(ds_cfg)
        if wrist_image:
            _check_wrist_camera(ds_cfg, spec)
        opts = SampleOptions(
            stage=stage, image_size=image_size, num_points=num_points, num_arms=num_arms,
            action_horizon=action_horizon, action_source=source, anchors=anchors, rotation=config.rotation,
            keyframes=resolve_keyframes(config, ds_cfg), point_cloud=config.point_cloud,
            foreground=config.foreground, state_dim=state_dim, wrist_image=wrist_image,
            object_positions=config.object_positions)
        cache = config.cache_samples
        episodes = reader.episode_dataset(
            builder, reader.shard_split(split, process_index, process_count),
            keys=std.step_keys(spec, wrist_image=wrist_image),
            seed=seed + 7919 * i, shuffle=shuffle and not cache, episode_shuffle_buffer=config.episode_shuffle_buffer,
            repeat=repeat and not cache, errors=errors)  # errors: a LeRobot episode's load error
        per_episode = _episodes_to_samples(episodes, ds_cfg.name, spec, statistics[ds_cfg.name], opts, errors,
                                           config.privileged_state, config.skip_bad_episodes)
        if cache:
            # one pass of processing, then every epoch reshuffles the cached episodes
            per_episode = per_episode.cache()
            if shuffle:
                per_episode = per_episode.shuffle(config.episode_shuffle_buffer, seed=seed + 7919 * i,
                                                  reshuffle_each_iteration=True)
            if repeat:
                per_episode = per_episode.repeat()
        samples = per_episode.unbatch()
        per_dataset.append((samples, ds_cfg.weight))

    ds = mixtures.sample_from_datasets([d for d, _ in per_dataset], [w for _, w in per_dataset], seed)
    if shuffle and config.shuffle_buffer > 0:
        ds = ds.shuffle(config.shuffle_buffer, seed=seed, reshuffle_each_iteration=True)
    ds = ds.batch(batch_size, drop_remainder=True).prefetch(tf.data.AUTOTUNE)
    options = tf.data.Options()
    options.deterministic = True
    ds = ds.with_options(options)
    return _batches(ds, text_tokenizer, config, stage, errors)


def _check_wrist_camera(ds_cfg: DatasetConfig, spec) -> None:
    """A rig dataset recorded without the wrist camera stores zeros there: refuse to train a
    wrist-camera policy on it (its metadata says ``wrist_image_present``)."""
    if spec.kind != "mla_rig":
        return  # other datasets' wrist views are not read: the model sees the wrist camera absent
    meta = pathlib.Path(ds_cfg.path) / "metadata.json"
    if meta.is_file() and not json.loads(meta.read_text()).get("wrist_image_present", False):
        raise DataError("the model reads the wrist camera ('wrist_image' in model.modalities) but this dataset "
                        "was recorded without one (metadata.json: wrist_image_present false); regenerate it "
                        "with `python -m mla_jax.sim.make_demos --wrist-camera`", dataset=ds_cfg.name,
                        key="observation/wrist_image")


def _episodes_to_samples(episodes, name, spec, stats, opts: SampleOptions, errors: list,
                         privileged: bool = False, skip_bad: bool = False) -> tf.data.Dataset:
    structure = episodes.element_spec
    keys = sample_keys(opts.stage, opts.object_positions)
    tout = [_DTYPES.get(k, tf.float32) for k in keys]
    skipped = []  # the bad episodes' errors, counted in the log (skip_bad)

    def no_samples():
        # one episode's zero samples, in the shapes and dtypes of real ones (images before resizing)
        out = []
        for k, dtype in zip(keys, tout):
            shape = (0, 1, 1, 3) if k in ("image", "wrist_image", "future_image") else (0,) + tuple(
                1 if d is None else d for d in _sample_shape(k, opts)[1:])
            out.append(np.zeros(shape, dtype.as_numpy_dtype) if k != "instruction" else np.zeros((0,), object))
        return out

    def process(*flat):
        raw = tf.nest.pack_sequence_as(structure, list(flat))
        raw["episode_id"] = raw["episode_id"].decode() if isinstance(raw["episode_id"], bytes) else str(raw["episode_id"])
        try:
            ep = _standardize(raw, name, spec, privileged)
            out = episode_samples(ep, stats, opts)
        except DataError as e:
            if skip_bad:
                skipped.append(e)
                log.warning("skipped bad episode %d of dataset %r (config.data.skip_bad_episodes): %s",
                            len(skipped), name, e)
                return no_samples()
            errors.append(e)
            raise
        return [out[k] for k in keys]

    def per_episode(episode):
        values = tf.numpy_function(process, tf.nest.flatten(episode), tout, stateful=False)
        out = dict(zip(keys, values))
        for k in ("image", "wrist_image", "future_image"):
            if k in out:
                out[k].set_shape((None, None, None, 3))
        if "future_foreground" in out:
            out["future_foreground"].set_shape((None, None, None))
        size = (opts.image_size, opts.image_size)
        out["image"] = _resize_images(out["image"], size)
        out["wrist_image"] = (_resize_images(out["wrist_image"], size) if opts.wrist_image
                              else tf.cast(out["wrist_image"], tf.float32))
        if "future_image" in out:
            out["future_image"] = _resize_images(out["future_image"], size)
            mask = tf.image.resize(tf.cast(out["future_foreground"], tf.uint8)[..., None], size, method="nearest")
            out["future_foreground"] = tf.cast(mask[..., 0], tf.bool)
        for k, v in out.items():
            v.set_shape(_sample_shape(k, opts))
        return out

    # one element per episode (its samples stacked); the caller unbatches, after caching if asked
    return episodes.map(per_episode, num_parallel_calls=tf.data.AUTOTUNE, deterministic=True)


def _resize_images(images_u8, size):
    images = tf.cast(images_u8, tf.float32) / 255.0
    return tf.clip_by_value(tf.image.resize(images, size, method="bilinear", antialias=True), 0.0, 1.0)


def _sample_shape(key: str, o: SampleOptions):
    """A sample key's shape after resizing, with a leading None (the episode's samples)."""
    if key == "wrist_image" and not o.wrist_image:
        return (None, 1, 1, 3)  # the absent placeholder of a model without the wrist camera
    if key in MODALITY:  # the modality inputs: their declared shapes (mla_jax.types.MODALITY_SPECS)
        return (None,) + tuple(MODALITY[key].sample_shape(o))
    s, n, a, h = o.image_size, o.num_points, o.num_arms, o.action_horizon
    shapes = {
        "future_image": (s, s, 3), "future_foreground": (s, s), "intrinsics": (3, 3), "extrinsics": (4, 4),
        "fingertip_pos": (a, 3), "future_point_cloud": (n, 3), "future_tactile": (a, TACTILE_DIM_PER_ARM),
        "actions": (h, a * ACTION_DIM_PER_ARM), "action_mask": (h,), "object_position": (None, 3),
    }
    return (None,) + shapes.get(key, ())


def _batches(ds: tf.data.Dataset, tokenizer, config: DataConfig, stage: str, errors: list) -> Iterator[Batch]:
    it = ds.as_numpy_iterator()
    while True:
        try:
            b = next(it)
        except StopIteration:
            return
        except tf.errors.OpError as e:
            if errors:
                raise errors[0] from None
            if isinstance(e, tf.errors.DataLossError):
                names = ",".join(d.name for d in config.datasets)
                raise DataError(f"corrupted TFRecord data: {reader.op_message(e)}", dataset=names) from None
            raise
        yield to_batch(b, tokenizer, config.max_text_len, stage, truncate=config.truncate_text)


def to_batch(b: Dict[str, np.ndarray], tokenizer, max_text_len: int, stage: str, truncate: bool = True) -> Batch:
    """A batched sample dict (numpy) -> ``Batch``, tokenizing the instructions."""
    instructions = [x.decode("utf-8") if isinstance(x, bytes) else str(x) for x in b["instruction"]]
    tokens, mask = tokenize_instructions(tokenizer, instructions, max_text_len, truncate)
    obs = Observation(
        image=b["image"], wrist_image=b["wrist_image"], point_cloud=b["point_cloud"], tactile=b["tactile"], state=b["state"],
        text_tokens=tokens, text_mask=mask, intrinsics=b["intrinsics"], extrinsics=b["extrinsics"],
        fingertip_pos=b["fingertip_pos"], image_present=b["image_present"], wrist_image_present=b["wrist_image_present"],
        point_cloud_present=b["point_cloud_present"], tactile_present=b["tactile_present"],
        state_present=b["state_present"],
    )
    future = None
    if stage == "post":
        future = FutureTargets(image=b["future_image"], foreground=b["future_foreground"],
                               point_cloud=b["future_point_cloud"], tactile=b["future_tactile"],
                               present=b["future_present"])
    return Batch(observation=obs, actions=b["actions"], action_mask=b["action_mask"], future=future,
                 object_position=b.get("object_position"))
