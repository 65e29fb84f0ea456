"""Batch sources for training: the rig's demonstrations (default), TFDS dirs, or synthetic.

Every source is an iterator of numpy :class:`mla_jax.types.Batch` that can start at a given
batch index, so a resumed run sees exactly the batches the uninterrupted run would have.
"""
from __future__ import annotations

import itertools
import logging
import pathlib
from typing import Iterator, Optional

import numpy as np

from mla_jax.errors import ConfigError
from mla_jax.model.config import MLAConfig
from mla_jax.training.config import object_position_objects
from mla_jax.types import TACTILE_DIM_PER_ARM, Batch, FutureTargets, Observation

log = logging.getLogger(__name__)


def synthetic_batch(model: MLAConfig, batch_size: int, seed: int, index: int, *, future: bool = True,
                    num_objects: int = 0) -> Batch:
    """Random but well-formed batch number ``index`` (a pure function of seed and index).

    FOR TESTS OF THE TRAINING MACHINERY ONLY: there is nothing to learn in it.
    """
    rng = np.random.default_rng([seed, index])
    b, a, n = batch_size, model.num_arms, model.num_points
    s = model.image_size
    f32 = np.float32
    # Camera 1 m above the workspace looking down (+z forward), so point tokens project in view.
    focal = s / 1.2
    k = np.array([[focal, 0, s / 2], [0, focal, s / 2], [0, 0, 1]], f32)
    e = np.eye(4, dtype=f32)
    e[2, 3] = 1.0
    points = rng.uniform(-0.4, 0.4, (b, n, 3)).astype(f32)
    text_len = model.max_text_len
    lengths = rng.integers(1, text_len + 1, b)
    obs = Observation(
        image=rng.uniform(0, 1, (b, s, s, 3)).astype(f32),
        wrist_image=rng.uniform(0, 1, (b, s, s, 3)).astype(f32),
        point_cloud=points,
        tactile=rng.normal(0, 1, (b, a, TACTILE_DIM_PER_ARM)).astype(f32),
        state=rng.uniform(-1, 1, (b, model.state_dim)).astype(f32),
        text_tokens=rng.integers(3, min(model.llama.vocab_size, 256), (b, text_len)).astype(np.int32),
        text_mask=np.arange(text_len)[None] < lengths[:, None],
        intrinsics=np.broadcast_to(k, (b, 3, 3)).copy(),
        extrinsics=np.broadcast_to(e, (b, 4, 4)).copy(),
        fingertip_pos=rng.uniform(-0.3, 0.3, (b, a, 3)).astype(f32),
        image_present=np.ones(b, bool), wrist_image_present=np.ones(b, bool), point_cloud_present=np.ones(b, bool),
        tactile_present=np.ones(b, bool), state_present=np.ones(b, bool),
    )
    targets = None
    if future:
        targets = FutureTargets(
            image=rng.uniform(0, 1, (b, s, s, 3)).astype(f32),
            foreground=rng.uniform(0, 1, (b, s, s)) > 0.3,
            point_cloud=rng.uniform(-0.4, 0.4, (b, n, 3)).astype(f32),
            tactile=rng.normal(0, 1, (b, a, TACTILE_DIM_PER_ARM)).astype(f32),
            present=np.ones(b, bool),
        )
    actions = rng.uniform(-1, 1, (b, model.action_horizon, model.action_dim)).astype(f32)
    positions = rng.uniform(-1, 1, (b, num_objects, 3)).astype(f32) if num_objects else None
    return Batch(observation=obs, actions=actions,
                 action_mask=np.ones((b, model.action_horizon), bool), future=targets, object_position=positions)


class BatchSource:
    """An iterator of batches from ``start``, plus what a checkpoint must carry about the data."""

    def __init__(self, iterator: Iterator[Batch], stats=None, tokenizer=None, description: str = ""):
        self._it = iterator
        self.stats = stats
        self.tokenizer = tokenizer
        self.description = description

    def __iter__(self):
        return self

    def __next__(self) -> Batch:
        return next(self._it)


def demo_dirs(config) -> list[tuple[str, pathlib.Path]]:
    """``(task, TFDS version dir)`` of the rig's default demonstrations: ``config.data.demo_tasks``
    (default every base rig task, ``sim.tasks.DEFAULT_TASKS``, with ``config.model.num_arms`` arms) under ``config.data.demos_dir``,
    whether or not they exist yet."""
    from mla_jax.sim import rlds_writer
    from mla_jax.sim.tasks import DEFAULT_TASKS, TASK_NAMES, get_task

    root = pathlib.Path(config.data.demos_dir).expanduser()
    arms = int(config.model.num_arms)
    tasks = [t for t in config.data.demo_tasks.split(",") if t] or [
        t for t in DEFAULT_TASKS if get_task(t).num_arms == arms]
    unknown = [t for t in tasks if t not in TASK_NAMES]
    if unknown:
        raise ValueError(f"config.data.demo_tasks: unknown rig tasks {unknown}; choose from {TASK_NAMES}")
    wrong = [t for t in tasks if get_task(t).num_arms != arms]
    if wrong:
        raise ValueError(f"config.data.demo_tasks: {wrong} do not have config.model.num_arms={arms} arms")
    return [(t, root / rlds_writer.dataset_name(t) / rlds_writer.DATASET_VERSION) for t in tasks]


def default_demos(config, *, progress: bool = True) -> list[str]:
    """The rig's demonstration datasets of :func:`demo_dirs`, made first if missing (as TFDS
    version dirs ``<demos_dir>/mla_rig_<task>/1.0.0``)."""
    from mla_jax.sim import make_demos

    root = pathlib.Path(config.data.demos_dir).expanduser()
    dirs = []
    for task, path in demo_dirs(config):
        if not (path / "dataset_info.json").exists():
            log.info("no demonstrations of %r under %s: generating %d episodes", task, root,
                     int(config.data.demo_episodes))
            summary = make_demos.generate_demos(task, int(config.data.demo_episodes), root, progress=progress)
            path = pathlib.Path(summary["path"])
        dirs.append(str(path))
    return dirs


TOKENIZER_NAMES = ("bytes", "rig_words")


def rig_instructions() -> list[str]:
    """The rig tasks' instructions (what the ``rig_words`` tokenizer is trained on)."""
    from mla_jax.sim.tasks import TASK_NAMES, get_task

    return list(dict.fromkeys(get_task(t).instruction for t in TASK_NAMES))


def text_tokenizer(config, model: MLAConfig):
    """The instruction tokenizer ``config.data.tokenizer`` names, with the prompt ``config.data.prompt``
    ('openvla' | 'bare').

    ``config.data.tokenizer``: 'bytes' (byte level, fits any vocabulary of 259+), 'rig_words' (one
    id per word of the rig's instructions, bytes for other text: ``TextTokenizer.word_level``), a
    SentencePiece ``.model`` file, or '' for the preset's default ('rig_words' for the rig
    preset, whose 16 text slots hold the longest rig instruction's 11 words; else 'bytes'). With
    'rig_words', text slots (``config.model.max_text_len``) too few for a rig instruction are
    warned about.
    """
    from mla_jax.tokenizers.text import PROMPTS, TextTokenizer

    rig = config.model.preset == "rig"
    # the rig preset's text slots hold the bare instruction, not OpenVLA's 49-byte wrapper
    prompt = config.data.get("prompt", "") or ("bare" if rig else "openvla")
    if prompt not in PROMPTS:
        raise ConfigError(f"config.data.prompt={prompt!r}; choose one of {sorted(PROMPTS)}")
    name = config.data.tokenizer or ("rig_words" if rig else "bytes")
    template = PROMPTS[prompt]
    if name == "bytes":
        tok = TextTokenizer.byte_level(prompt_template=template)
    elif name == "rig_words":
        instructions = rig_instructions()
        tok = TextTokenizer.word_level(instructions, prompt_template=template)
        longest = max(len(tok.encode(tok.prompt(i))) for i in instructions)
        if longest > model.max_text_len:
            log.warning("config.data.tokenizer='rig_words': the longest rig instruction is %d tokens, over the "
                        "model's %d text slots (it will be cut)", longest, model.max_text_len)
    elif name.endswith(".model") or pathlib.Path(name).expanduser().exists():
        tok = TextTokenizer.from_sentencepiece(pathlib.Path(name).expanduser(), prompt_template=template)
    else:
        raise ConfigError(f"config.data.tokenizer={name!r}: not a SentencePiece .model file; or choose one "
                          f"of {TOKENIZER_NAMES}")
    if tok.vocab_size > model.llama.vocab_size:
        raise ConfigError(f"config.data.tokenizer: its vocabulary ({tok.vocab_size}) exceeds the model's "
                          f"llama.vocab_size ({model.llama.vocab_size}) for preset {config.model.preset!r}")
    return tok


CACHE_AUTO_BYTES = 2 << 30  # 'auto' caches datasets whose files total less than this


def _cache_samples(config, dirs) -> bool:
    """``config.data.cache_samples``: 'on', 'off', or 'auto' (on when the datasets' files are small)."""
    mode = config.data.get("cache_samples", "auto")
    if mode not in ("auto", "on", "off"):
        raise ValueError(f"config.data.cache_samples={mode!r}; 'auto', 'on' or 'off'")
    if mode != "auto":
        return mode == "on"
    size = sum(f.stat().st_size for d in dirs for f in pathlib.Path(d).expanduser().glob("*") if f.is_file())
    return size < CACHE_AUTO_BYTES


def data_config(config, model: MLAConfig, dirs):
    """The pipeline's :class:`mla_jax.data.DataConfig` for TFDS version dirs ``<root>/<name>/<version>``."""
    from mla_jax.data import DataConfig, DatasetConfig
    from mla_jax.data.config import KeyframeConfig

    datasets = []
    for d in dirs:
        path = pathlib.Path(d).expanduser()
        if not path.exists():
            raise FileNotFoundError(f"config.data.dataset_dirs: {path} does not exist")
        datasets.append(DatasetConfig(name=path.parent.name, path=str(path),
                                      action_source=config.data.action_source or None,
                                      anchors=config.data.anchors or None))
    return DataConfig(datasets=tuple(datasets), max_text_len=model.max_text_len,
                      keyframes=KeyframeConfig(mode=str(config.data.get("keyframe_mode", "")) or None),
                      shuffle_buffer=int(config.data.shuffle_buffer),
                      privileged_state=bool(config.data.privileged_state),
                      object_positions=object_position_objects(config) > 0,
                      action_bounds=str(config.data.get("action_bounds", "")),
                      statistics_file=str(config.data.get("statistics_file", "")),
                      skip_bad_episodes=bool(config.data.get("skip_bad_episodes", False)),
                      cache_samples=_cache_samples(config, dirs))


def make_source(config, model: MLAConfig, *, start: int = 0, batch_size: Optional[int] = None,
                process_index: int = 0, process_count: int = 1) -> BatchSource:
    """The configured batch source, positioned at batch ``start``.

    With several processes each gets ``batch_size // process_count`` rows of every global batch.
    """
    global_bs = int(batch_size or config.batch_size)
    if global_bs % process_count:
        raise ValueError(f"config.batch_size={global_bs} is not divisible by {process_count} processes")
    per_process = global_bs // process_count
    if config.data.synthetic:
        future = config.stage == "post"
        lo = process_index * per_process
        objects = object_position_objects(config)
        it = (_slice_batch(synthetic_batch(model, global_bs, int(config.seed), i, future=future, num_objects=objects),
                           lo, lo + per_process) for i in itertools.count(start))
        return BatchSource(it, description="synthetic (test-only)")
    from mla_jax import data as data_lib

    dirs = [d for d in config.data.dataset_dirs.split(",") if d] or default_demos(
        config, progress=bool(config.progress_bar))
    dcfg = data_config(config, model, dirs)
    stats = data_lib.dataset_statistics(dcfg)
    tok = text_tokenizer(config, model)
    it = iter(data_lib.make_dataset(
        dcfg, split="train", batch_size=per_process, seed=int(config.seed), text_tokenizer=tok,
        image_size=model.image_size, num_points=model.num_points, num_arms=model.num_arms,
        action_horizon=model.action_horizon, state_dim=model.state_dim,
        wrist_image="wrist_image" in model.modalities, stage=config.stage, process_index=process_index,
        process_count=process_count, statistics=stats))
    # Deterministic skip: the pipeline is seeded, so dropping `start` batches reproduces the
    # position an interrupted run had reached.
    for _ in range(start):
        next(it)
    return BatchSource(it, stats=stats, tokenizer=tok, description=",".join(str(d) for d in dirs))


def _slice_batch(batch: Batch, lo: int, hi: int) -> Batch:
    if lo == 0 and hi == batch.actions.shape[0]:
        return batch
    import jax

    return jax.tree.map(lambda x: x[lo:hi], batch)
