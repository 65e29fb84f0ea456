"""Orbax checkpoints of a training run, self-describing for the evaluator.

A workdir holds ``checkpoints/<step>/`` with these items:

* ``params``: ``{'policy': ..., 'heads': ..., 'decoders': ...}`` (what inference needs is ``policy``);
* ``train``: the rest of the train state (``step``, ``opt_state``, ``rng``) for resuming;
* ``ema`` (runs with ``config.optimizer.ema_decay > 0``): the moving average of ``params``, the
  weights inference loads when present;
* ``meta`` (JSON): the training config, the model config, the dataset statistics, the text
  tokenizer, and the number of batches the run has consumed (the data position to resume at).

``config.json``, ``dataset_statistics.json`` (OpenVLA's format) and ``assets/<dataset>/norm_stats.json``
(openpi's) are also written at the workdir's top level, for people and other stacks to read.

Faults: orbax commits a step atomically (a save killed midway leaves only a temporary folder that
is never listed), so the steps listed are whole unless a file was damaged afterwards. Resuming
(:meth:`Checkpointer.restore_newest_good`) restores the newest step that reads back completely and
moves damaged newer steps aside to ``<workdir>/corrupt_checkpoints/`` (kept, not deleted), each
with a warning naming the step and the error; a checkpoint that reads back fine but does not fit
the model (a changed config) is a :class:`CheckpointMismatchError` naming the parameter, never a
reason to fall back. Readers for inference (:func:`read_checkpoint`) raise :class:`CheckpointError`
naming the step folder and the unreadable item.
"""
from __future__ import annotations

import dataclasses
import importlib
import json
import logging
import pathlib
import shutil
from typing import Any, Optional

import jax
import orbax.checkpoint as ocp

from mla_jax.errors import MissingPathError, UserError
from mla_jax.model.config import MLAConfig

log = logging.getLogger(__name__)

META_VERSION = 1
ITEMS = ("params", "train", "meta", "ema")


CORRUPT_DIR = "corrupt_checkpoints"


class CheckpointError(UserError, ValueError):
    """A checkpoint that cannot be read: the message names the step folder and the item."""


class CheckpointMismatchError(CheckpointError):
    """A readable checkpoint whose arrays do not fit the model being built (a changed config)."""


def _first_line(error: BaseException, limit: int = 300) -> str:
    """The first line of the root cause's message (orbax wraps TensorStore's precise error, e.g.
    'OUT_OF_RANGE: Error reading "opt_state..."', in generic ones)."""
    seen = [error]
    while (seen[-1].__cause__ or seen[-1].__context__) is not None and len(seen) < 20:
        seen.append(seen[-1].__cause__ or seen[-1].__context__)
    root = seen[-1]
    text = next((line.strip() for line in str(root).splitlines() if line.strip()), type(root).__name__)
    return text if len(text) <= limit else text[:limit] + "..."


def _key_name(entry) -> str:
    for attr in ("key", "idx", "name"):
        if hasattr(entry, attr):
            return str(getattr(entry, attr))
    return str(entry)


def leaf_shapes(tree) -> dict[str, tuple]:
    """``{'a/b/0/c': shape}`` for every array leaf (orbax metadata or arrays; optax states' named
    fields and the dict keys orbax stores them under give the same names)."""
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {"/".join(_key_name(k) for k in path): tuple(leaf.shape) for path, leaf in flat
            if hasattr(leaf, "shape")}


def compare_shapes(stored: dict, wanted: dict, item: str) -> list[str]:
    """Human-readable differences between two :func:`leaf_shapes` maps (at most 5 + a count)."""
    problems = [f"{item}/{k}: checkpoint {stored[k]}, model {wanted[k]}"
                for k in sorted(set(stored) & set(wanted)) if stored[k] != wanted[k]]
    problems += [f"{item}/{k}: in the model, not in the checkpoint" for k in sorted(set(wanted) - set(stored))]
    problems += [f"{item}/{k}: in the checkpoint, not in the model" for k in sorted(set(stored) - set(wanted))]
    return problems[:5] + ([f"... and {len(problems) - 5} more"] if len(problems) > 5 else [])


def has_item(step_dir, name: str) -> bool:
    """Whether a saved step folder holds the item ``name`` (``ema`` exists only for EMA runs)."""
    return (pathlib.Path(step_dir) / name).is_dir()


def serialize_tokenizer(tokenizer) -> Optional[dict]:
    """``{'class': 'module:Name', 'json': tokenizer.to_json()}`` (None for no tokenizer)."""
    if tokenizer is None:
        return None
    to_json = getattr(tokenizer, "to_json", None)
    if to_json is None:
        raise TypeError(f"tokenizer {type(tokenizer).__name__} has no to_json(); cannot save it "
                        "beside the checkpoint")
    cls = type(tokenizer)
    return {"class": f"{cls.__module__}:{cls.__qualname__}", "json": to_json()}


def deserialize_tokenizer(blob: Optional[dict]):
    if blob is None:
        return None
    module, name = blob["class"].split(":")
    cls = getattr(importlib.import_module(module), name)
    return cls.from_json(blob["json"])


def _stats_to_json(stats) -> Optional[dict]:
    if stats is None:
        return None
    return {name: s.to_json() if hasattr(s, "to_json") else s for name, s in stats.items()}


def stats_from_json(blob):
    """{dataset name: DatasetStatistics} from a checkpoint meta's ``dataset_statistics`` (None stays None)."""
    if blob is None:
        return None
    from mla_jax.data.normalization import DatasetStatistics

    return {name: DatasetStatistics.from_json(d) for name, d in blob.items()}


class Checkpointer:
    """Async saving of the latest ``keep`` steps of a run, and restoring the latest one."""

    def __init__(self, workdir, *, keep: int = 3, async_save: bool = True):
        self.workdir = pathlib.Path(workdir).expanduser().resolve()
        self.workdir.mkdir(parents=True, exist_ok=True)
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=True, enable_async_checkpointing=async_save)
        self.manager = ocp.CheckpointManager(
            self.workdir / "checkpoints", options=options, item_names=ITEMS)

    def latest_step(self) -> Optional[int]:
        return self.manager.latest_step()

    def save(self, step: int, state, meta: dict, *, force: bool = False) -> bool:
        train = {"step": state.step, "opt_state": state.opt_state, "rng": state.rng}
        meta = dict(meta, version=META_VERSION, step=int(step))
        items = dict(params=ocp.args.StandardSave(state.params), train=ocp.args.StandardSave(train),
                     meta=ocp.args.JsonSave(meta))
        if state.ema_params is not None:
            items["ema"] = ocp.args.StandardSave(state.ema_params)
        return self.manager.save(step, args=ocp.args.Composite(**items), force=force)

    def step_dir(self, step: int) -> pathlib.Path:
        return self.workdir / "checkpoints" / str(step)

    def check_compatible(self, step: int, abstract_state) -> None:
        """Raises :class:`CheckpointMismatchError` when the stored arrays (read from orbax's
        metadata, not the data) do not have the model's names and shapes, and
        :class:`CheckpointError` when that metadata cannot be read."""
        wanted = {"params": abstract_state.params,
                  "train": {"step": abstract_state.step, "opt_state": abstract_state.opt_state,
                            "rng": abstract_state.rng}}
        problems = []
        for item, target in wanted.items():
            path = self.step_dir(step) / item
            try:
                with ocp.StandardCheckpointer() as reader:
                    metadata = reader.metadata(path)
            except Exception as error:  # orbax raises many types for unreadable files
                raise CheckpointError(f"checkpoint {path}: cannot read the {item!r} metadata: "
                                      f"{_first_line(error)}") from error
            tree = getattr(metadata, "item_metadata", metadata)
            problems += compare_shapes(leaf_shapes(tree), leaf_shapes(target), item)
        if problems:
            raise CheckpointMismatchError(
                f"checkpoint {self.step_dir(step)} does not fit the model this config builds (was the "
                f"model or optimizer config changed?): " + "; ".join(problems))

    def restore_newest_good(self, abstract_state):
        """-> ``(state, meta, step)`` of the newest step that restores completely, or None when the
        workdir has no checkpoint. Newer steps that fail to read are moved to
        ``<workdir>/corrupt_checkpoints/<step>`` with a warning; if none reads, nothing is moved
        and a :class:`CheckpointError` lists each step's error."""
        steps = sorted(self.manager.all_steps(), reverse=True)
        failures = []
        for step in steps:
            try:
                self.check_compatible(step, abstract_state)
                state, meta = self.restore(step, abstract_state)
                if "batches_consumed" not in meta:
                    raise CheckpointError(f"checkpoint {self.step_dir(step)}: its meta has no 'batches_consumed'")
            except CheckpointMismatchError:
                raise
            except Exception as error:  # a damaged step: try the one before it
                reason = _first_line(error)
                log.warning("checkpoint step %d in %s cannot be restored (%s); trying the previous step",
                            step, self.workdir, reason)
                failures.append((step, reason))
                continue
            for bad, reason in failures:
                self._set_aside(bad, reason)
            if failures:
                self.manager.reload()
            return state, meta, step
        if failures:
            raise CheckpointError(f"no checkpoint in {self.workdir / 'checkpoints'} restores: " + "; ".join(
                f"step {s}: {r}" for s, r in failures))
        return None

    def _set_aside(self, step: int, reason: str) -> pathlib.Path:
        target_root = self.workdir / CORRUPT_DIR
        target_root.mkdir(exist_ok=True)
        target = target_root / str(step)
        n = 1
        while target.exists():
            target, n = target_root / f"{step}.{n}", n + 1
        shutil.move(str(self.step_dir(step)), str(target))
        (target / "WHY.txt").write_text(reason + "\n")
        log.warning("moved the unreadable checkpoint step %d to %s", step, target)
        return target

    def restore(self, step: int, abstract_state):
        """-> (state, meta); ``abstract_state`` gives the tree structure, shapes and shardings."""
        train = {"step": abstract_state.step, "opt_state": abstract_state.opt_state,
                 "rng": abstract_state.rng}
        items = dict(params=ocp.args.StandardRestore(abstract_state.params),
                     train=ocp.args.StandardRestore(train), meta=ocp.args.JsonRestore())
        want_ema = abstract_state.ema_params is not None
        has_ema = has_item(self.workdir / "checkpoints" / str(step), "ema")
        if want_ema and has_ema:
            items["ema"] = ocp.args.StandardRestore(abstract_state.ema_params)
        out = self.manager.restore(step, args=ocp.args.Composite(**items))
        ema = None
        if want_ema:
            # a run that turns the average on when resuming starts it at the restored weights
            ema = out["ema"] if has_ema else jax.tree.map(lambda x: x.copy(), out["params"])
        state = abstract_state.replace(params=out["params"], step=out["train"]["step"],
                                       opt_state=out["train"]["opt_state"], rng=out["train"]["rng"],
                                       ema_params=ema)
        return state, out["meta"]

    def write_readable(self, meta: dict) -> None:
        """At the workdir top (process 0): config.json, the normalization as OpenVLA's
        dataset_statistics.json and as openpi's assets/<dataset>/norm_stats.json."""
        if jax.process_index() != 0:
            return
        (self.workdir / "config.json").write_text(json.dumps(
            {"train": meta["train_config"], "model": meta["model_config"]}, indent=1))
        stats = stats_from_json(meta.get("dataset_statistics"))
        if stats is not None:
            from mla_jax.data.normalization import save_stats

            save_stats(self.workdir / "dataset_statistics.json", stats)
            for name, s in stats.items():
                (self.workdir / "assets" / name).mkdir(parents=True, exist_ok=True)
                (self.workdir / "assets" / name / "norm_stats.json").write_text(json.dumps(s.to_openpi(), indent=1))

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()


def make_meta(train_config, model: MLAConfig, stats, tokenizer, batches_consumed: int) -> dict:
    return {
        "train_config": json.loads(train_config.to_json()),
        "model_config": model.to_dict(),
        "dataset_statistics": _stats_to_json(stats),
        "tokenizer": serialize_tokenizer(tokenizer),
        "batches_consumed": int(batches_consumed),
    }


def _resolve(path) -> tuple[pathlib.Path, int]:
    """A workdir, its checkpoints/ folder or one step folder -> (checkpoints folder, step)."""
    path = pathlib.Path(path).expanduser().resolve()
    if not path.exists():
        raise MissingPathError(f"checkpoint path {path} does not exist")
    if (path / "checkpoints").is_dir():
        path = path / "checkpoints"
    if path.name.isdigit() and (path / "meta").exists():
        return path.parent, int(path.name)
    steps = sorted(int(p.name) for p in path.iterdir() if p.name.isdigit() and (p / "meta").exists())
    if not steps:
        raise MissingPathError(f"no finished checkpoint under {path} (expected <step>/meta)")
    return path, steps[-1]


def read_checkpoint(path, *, items=("params", "meta")) -> tuple[dict, int]:
    """Restores the named items of the latest (or the given) step without a target structure."""
    root, step = _resolve(path)
    out = {}
    with ocp.CheckpointManager(root, item_names=ITEMS,
                               options=ocp.CheckpointManagerOptions(read_only=True)) as mgr:
        for name in items:  # one item at a time, so that an error names the unreadable one
            arg = ocp.args.JsonRestore() if name == "meta" else ocp.args.StandardRestore()
            try:
                out[name] = mgr.restore(step, args=ocp.args.Composite(**{name: arg}))[name]
            except Exception as error:  # orbax raises many types for damaged files
                raise CheckpointError(f"checkpoint {root / str(step)}: cannot read item {name!r}: "
                                      f"{_first_line(error)}") from error
    return out, step


def read_weights(path, *, ema: bool = True) -> tuple[dict, dict, int, bool]:
    """``(weights, meta, step, used_ema)`` of the latest (or the given) step: the moving average
    when ``ema`` and the run kept one, else the trained parameters."""
    root, step = _resolve(path)
    use_ema = ema and has_item(root / str(step), "ema")
    name = "ema" if use_ema else "params"
    out, _ = read_checkpoint(root / str(step), items=(name, "meta"))
    return out[name], out["meta"], step, use_ema


@dataclasses.dataclass(frozen=True)
class PolicyCheckpoint:
    """What a checkpoint holds for running its policy (one read of params and meta).

    params: the policy's ``{'params': ...}`` variables dict for ``MLAPolicy.apply`` /
    ``sample_actions``; statistics: ``{dataset name: DatasetStatistics}`` or None;
    inputs: the modalities it was trained on (its config's ``inputs``), None when the meta
    records no training config; execute_steps: the actions of each predicted chunk to execute
    per policy call (its config's ``eval.execute_steps``; 0 when not recorded: half the horizon);
    noise_scale: the initial diffusion noise's scale to sample with (``eval.noise_scale``; 1 when
    not recorded);
    action_source: what its actions are, 'keyframe' (pose deltas to the next keyframe: evaluate
    it with keyframe execution) or 'recorded' (per-step actions: execute them as chunks), from its
    config's ``data.action_source`` or, when that is '' (each dataset's registry default), from
    the datasets it has statistics for ('' when unknown, 'mixed' when they disagree).
    """

    config: MLAConfig
    params: Any
    statistics: Any
    tokenizer: Any
    inputs: Optional[tuple]
    execute_steps: int = 0
    noise_scale: float = 1.0
    privileged_state: bool = False  # its config's data.privileged_state (object poses in the state)
    action_source: str = ""  # 'keyframe' | 'recorded' | 'mixed' | '' (unknown)
    ema: bool = False  # the weights are the run's moving average


def resolve_action_source(train_config: dict, dataset_names) -> str:
    """The action source a training config used: its ``data.action_source``, or when that is ''
    the registry default shared by ``dataset_names`` ('' if none are known, 'mixed' if they differ)."""
    explicit = (train_config.get("data") or {}).get("action_source", "") or ""
    if explicit:
        return explicit
    from mla_jax.data.registry import get_spec

    sources = set()
    for name in dataset_names or ():
        try:
            sources.add(get_spec(name).default_action_source)
        except KeyError:
            return ""
    if not sources:
        return ""
    return sources.pop() if len(sources) == 1 else "mixed"


def load_policy_checkpoint(path, *, ema: bool = True) -> PolicyCheckpoint:
    """``path``: a training workdir (its latest checkpoint) or one ``checkpoints/<step>`` folder.

    With ``ema`` (the default) the policy's weights are the moving average when the run kept one.
    """
    weights, meta, _, use_ema = read_weights(path, ema=ema)
    train_config = meta.get("train_config") or {}
    inputs = train_config.get("inputs")
    statistics = stats_from_json(meta.get("dataset_statistics"))
    return PolicyCheckpoint(
        config=MLAConfig.from_dict(meta["model_config"]),
        params={"params": weights["policy"]},
        statistics=statistics,
        tokenizer=deserialize_tokenizer(meta.get("tokenizer")),
        inputs=None if inputs is None else tuple(inputs),
        execute_steps=int((train_config.get("eval") or {}).get("execute_steps", 0)),
        noise_scale=float((train_config.get("eval") or {}).get("noise_scale", 1.0)),
        privileged_state=bool((train_config.get("data") or {}).get("privileged_state", False)),
        action_source=resolve_action_source(train_config, sorted(statistics or {})),
        ema=use_ema,
    )


def load_checkpoint(path) -> tuple[MLAConfig, Any, Any, Any]:
    """``(MLAConfig, policy params, dataset statistics, text tokenizer)``: see ``load_policy_checkpoint``."""
    ckpt = load_policy_checkpoint(path)
    return ckpt.config, ckpt.params, ckpt.statistics, ckpt.tokenizer
