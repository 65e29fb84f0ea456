"""The training loop: build, (re)start, step, log, checkpoint, stop cleanly."""
from __future__ import annotations

import dataclasses
import functools
import logging
import math
import signal
import time
from typing import Any, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import optax

from mla_jax.model.config import MLAConfig
from mla_jax.training import checkpoints as ckpt_lib
from mla_jax.training import sharding as shard_lib
from mla_jax.training.config import model_config, validate
from mla_jax.training.data import make_source, synthetic_batch
from mla_jax.training.logging_utils import MetricsWriter
from mla_jax.training.objective import TrainModules, build_modules
from mla_jax.training.optimizer import learning_rate_schedule, make_optimizer
from mla_jax.training.state import (create_state, init_boxed_params, init_params,
                                    log_merge_report, merge_params)
from mla_jax.training.step import jit_train_step

log = logging.getLogger(__name__)


class NonFiniteLossError(FloatingPointError):
    """Raised when a step's loss or gradient norm is NaN or inf."""


def with_sharding(abstract, shardings):
    return jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, shardings)


def uses_ema(config: ml_collections.ConfigDict) -> bool:
    """Whether the run keeps a moving average of its weights (``config.optimizer.ema_decay > 0``)."""
    return float(config.optimizer.get("ema_decay", 0.0)) > 0.0


@dataclasses.dataclass(frozen=True)
class TrainSetup:
    """What ``setup`` builds for a run (no checkpoint I/O)."""

    model: MLAConfig
    modules: TrainModules
    mesh: jax.sharding.Mesh
    tx: optax.GradientTransformation
    param_shardings: Any  # pytree of NamedSharding, like the parameters
    state_shardings: Any  # pytree of NamedSharding, like the TrainState
    abstract_state: Any  # the TrainState as ShapeDtypeStructs
    params: Any  # fresh sharded parameters; None with abstract_only
    example: Any  # the one-row synthetic Batch the shapes were traced with


def setup(config: ml_collections.ConfigDict, policy: Optional[nn.Module] = None, *,
          abstract_only: bool = False) -> TrainSetup:
    """Modules, optimizer, mesh, shardings and fresh (sharded) parameters. No checkpoint I/O.

    With ``abstract_only`` nothing is allocated: ``params`` is None and ``abstract_state``
    describes the state (for lowering and compiling a step, e.g. at 7B scale).
    """
    model = model_config(config)
    modules = build_modules(config, model, policy)
    mesh = shard_lib.make_mesh(config.mesh, int(config.batch_size))
    shards = mesh.shape["data"] * mesh.shape["fsdp"]
    if int(config.batch_size) % shards:
        raise ValueError(f"config.batch_size={config.batch_size} is not divisible by the mesh's "
                         f"data x fsdp = {shards} batch shards (config.mesh: {config.mesh.to_dict()})")
    example = jax.tree.map(jnp.asarray, synthetic_batch(model, 1, 0, 0, future=config.stage == "post"))
    rng = jax.random.key(int(config.seed))
    boxed = jax.eval_shape(functools.partial(init_boxed_params, modules), rng, example)
    p_shard = shard_lib.param_shardings(boxed, mesh)
    abstract_params = nn.meta.unbox(boxed)
    tx = make_optimizer(config.optimizer, int(config.steps), abstract_params)
    ema = uses_ema(config)
    abstract_state = jax.eval_shape(lambda p: create_state(p, tx, int(config.seed), ema), abstract_params)
    s_shard = shard_lib.state_shardings(abstract_state, p_shard, tx, mesh)

    @functools.partial(jax.jit, out_shardings=p_shard)
    def _init(key):
        return init_params(modules, key, example)

    params = None if abstract_only else _init(rng)
    return TrainSetup(model=model, modules=modules, mesh=mesh, tx=tx, param_shardings=p_shard,
                      state_shardings=s_shard, abstract_state=abstract_state, params=params, example=example)


def _init_from(path: str, params, shardings):
    loaded, _ = ckpt_lib.read_checkpoint(path, items=("params",))
    merged, report = merge_params(params, loaded["params"])
    log_merge_report(report, path)
    return jax.device_put(merged, shardings), report


def _draw_curves(workdir) -> None:
    """``curves.png`` beside ``metrics.jsonl``; a drawing failure is logged, never raised (the run's
    checkpoints and metrics are what matter)."""
    from mla_jax.training.curves import write_training_curves

    try:
        log.info("training curves: %s", write_training_curves(workdir))
    except (ValueError, OSError) as err:
        log.warning("no training curves drawn: %s", err)


def train(config: ml_collections.ConfigDict, *, policy: Optional[nn.Module] = None,
          stop_after: Optional[int] = None) -> dict:
    """Runs ``config.steps`` steps (resuming from the workdir when ``config.resume``).

    ``stop_after`` ends the run early after that global step (with a checkpoint), as an
    interruption would. Returns ``{'step', 'metrics', 'history', 'init_report', 'workdir'}``.
    """
    validate(config)
    shard_lib.maybe_initialize_distributed(config.distributed)
    built = setup(config, policy)
    model, modules, mesh, tx = built.model, built.modules, built.mesh, built.tx
    checkpointer = ckpt_lib.Checkpointer(config.workdir, keep=int(config.keep_checkpoints))
    params, init_report = built.params, None
    start = 0
    restored = None
    if config.resume:
        target = with_sharding(built.abstract_state, built.state_shardings)
        restored = checkpointer.restore_newest_good(target)
    if restored is None and config.init_from:
        params, init_report = _init_from(config.init_from, params, built.param_shardings)
    if restored is None:
        state = jax.jit(lambda p: create_state(p, tx, int(config.seed), uses_ema(config)),
                        out_shardings=built.state_shardings)(params)
    else:
        state, meta, _ = restored
        start = int(meta["batches_consumed"])
        log.info("resumed from %s at step %d", checkpointer.workdir, start)

    source = make_source(config, model, start=start, batch_size=int(config.batch_size),
                         process_index=jax.process_index(), process_count=jax.process_count())
    step_fn = jit_train_step(modules, tx, built.state_shardings, shard_lib.batch_sharding(mesh))
    lr_fn = learning_rate_schedule(config.optimizer, int(config.steps))
    writer = MetricsWriter(checkpointer.workdir)

    def meta(step):
        return ckpt_lib.make_meta(config, model, source.stats, source.tokenizer, step)

    checkpointer.write_readable(meta(start))
    stop = {"signal": None}

    def on_stop_signal(signum, _frame):
        if stop["signal"] is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt  # a second Ctrl-C: stop now (the last saved step stays usable)
        stop["signal"] = signum

    # SIGTERM (a scheduler) and the first SIGINT (Ctrl-C) finish the step, save it and exit
    previous = {s: signal.signal(s, on_stop_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    end = int(config.steps) if stop_after is None else min(int(config.steps), int(stop_after))
    history, metrics = [], {}
    bar = None
    if config.progress_bar and jax.process_index() == 0:
        from tqdm import tqdm

        bar = tqdm(total=int(config.steps), initial=start, desc=f"{config.stage}", dynamic_ncols=True)
    step = start
    try:
        tick, tick_step = time.perf_counter(), step
        with mesh:
            while step < end and stop["signal"] is None:
                batch = shard_lib.global_batch(next(source), mesh)
                state, metrics = step_fn(state, batch)
                step += 1
                metrics = {k: float(v) for k, v in metrics.items()}
                if not (math.isfinite(metrics["loss"]) and math.isfinite(metrics["grad_norm"])):
                    raise NonFiniteLossError(
                        f"non-finite loss at step {step}: " + ", ".join(
                            f"{k}={v:.4g}" for k, v in sorted(metrics.items()))
                        + f"; last good checkpoint: {checkpointer.latest_step()} in {checkpointer.workdir}")
                history.append(metrics["loss"])
                if step % int(config.log_every) == 0 or step == end:
                    now = time.perf_counter()
                    rate = (step - tick_step) / max(now - tick, 1e-9)
                    tick, tick_step = now, step
                    writer.write(step, dict(metrics, lr=float(lr_fn(step - 1)), steps_per_sec=rate))
                    if bar is not None:
                        bar.set_postfix(loss=f"{metrics['loss']:.4f}", steps_s=f"{rate:.2f}")
                if bar is not None:
                    bar.update(1)
                if step % int(config.save_every) == 0 and step < end:
                    checkpointer.save(step, state, meta(step))
        if stop["signal"] is not None:
            log.warning("signal %s: saving step %d before exit", stop["signal"], step)
        if step != checkpointer.latest_step():
            checkpointer.save(step, state, meta(step), force=True)
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        if bar is not None:
            bar.close()
        checkpointer.close()
        writer.close()
    if writer.enabled and writer.path.exists():
        _draw_curves(checkpointer.workdir)
    return {"step": step, "metrics": metrics, "history": history, "init_report": init_report,
            "workdir": str(checkpointer.workdir), "state": state}
