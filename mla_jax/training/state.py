"""Train state, its creation (sharded at birth) and loading matching weights from an earlier stage."""
from __future__ import annotations

import logging
from typing import Any

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from mla_jax.training.optimizer import param_path

log = logging.getLogger(__name__)


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # i32[]
    params: Any
    opt_state: Any
    rng: jax.Array  # the step's key is fold_in(rng, step), so a resumed run draws the same noise
    ema_params: Any = None  # exponential moving average of params (None: config.optimizer.ema_decay = 0)


def init_boxed_params(modules, rng: jax.Array, example) -> dict:
    """Parameters with the backbone's logical axis annotations kept (for sharding rules)."""
    p_rng, h_rng, d_rng = jax.random.split(rng, 3)
    obs = example.observation
    t = jnp.zeros((obs.batch_size,), jnp.int32)
    params = {"policy": modules.policy.init(p_rng, obs, example.actions, t)["params"]}
    d = modules.model.d_model
    if modules.uses_contrastive:
        dummy = {m: jnp.zeros((1, 1, d)) for m in ("image", "point_cloud", "tactile")}
        params["heads"] = modules.heads.init(h_rng, dummy)["params"]
    if modules.uses_future:
        params["decoders"] = modules.decoders.init(
            d_rng, jnp.zeros((1, 2, d)), jnp.ones((1, 2), bool))["params"]
    if modules.uses_object_position:
        params["object_head"] = modules.object_head.init(
            jax.random.fold_in(h_rng, 1), jnp.zeros((1, 2, d)), jnp.ones((1, 2), bool))["params"]
    return params


def init_params(modules, rng: jax.Array, example) -> dict:
    return nn.meta.unbox(init_boxed_params(modules, rng, example))


def merge_params(fresh: Any, loaded: Any) -> tuple[Any, dict]:
    """Takes every leaf of ``loaded`` whose path and shape match ``fresh``; keeps the rest fresh.

    Returns (merged, report) with report lists ``loaded``, ``new`` (in fresh only),
    ``mismatched`` ('path: loaded shape -> fresh shape') and ``unused`` (in loaded only).
    """
    flat_fresh = {param_path(p): v for p, v in jax.tree_util.tree_leaves_with_path(fresh)}
    flat_loaded = {param_path(p): v for p, v in jax.tree_util.tree_leaves_with_path(loaded)}
    report = {"loaded": [], "new": [], "mismatched": [], "unused": sorted(set(flat_loaded) - set(flat_fresh))}

    def pick(path, value):
        name = param_path(path)
        if name not in flat_loaded:
            report["new"].append(name)
            return value
        old = flat_loaded[name]
        if tuple(np.shape(old)) != tuple(np.shape(value)):
            report["mismatched"].append(f"{name}: {tuple(np.shape(old))} -> {tuple(np.shape(value))}")
            return value
        report["loaded"].append(name)
        return jnp.asarray(old, dtype=value.dtype)

    merged = jax.tree_util.tree_map_with_path(pick, fresh)
    return merged, report


def log_merge_report(report: dict, source: str) -> None:
    log.info("init_from %s: %d parameters loaded, %d new, %d mismatched, %d unused",
             source, len(report["loaded"]), len(report["new"]), len(report["mismatched"]),
             len(report["unused"]))
    for line in report["mismatched"]:
        log.warning("init_from %s: shape mismatch, kept fresh: %s", source, line)
    for name in report["new"]:
        log.info("init_from %s: new parameter: %s", source, name)
    for name in report["unused"]:
        log.info("init_from %s: not used by this stage: %s", source, name)


def create_state(params: Any, tx: optax.GradientTransformation, seed: int, ema: bool = False) -> TrainState:
    """A step-0 state; with ``ema`` the moving average starts at the initial parameters."""
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params),
                      rng=jax.random.key_data(jax.random.key(seed)),
                      ema_params=jax.tree.map(jnp.copy, params) if ema else None)


def ema_decay_at(step: jax.Array, max_decay: float, power: float = 0.75) -> jax.Array:
    """The averaging weight kept at ``step`` (0-based): ``min(max_decay, 1 - (1 + step)^-power)``.

    The warm-up (Diffusion Policy's ``EMAModel``, power 3/4) keeps the average from being
    dominated by the random initialization early on: 0 at step 0, 0.9 near step 20, 0.99 near 460.
    """
    step = jnp.asarray(step, jnp.float32)
    return jnp.clip(1.0 - (1.0 + step) ** -power, 0.0, max_decay)


def update_ema(ema_params: Any, params: Any, decay: jax.Array) -> Any:
    """``decay * ema + (1 - decay) * params``, leaf by leaf."""
    return jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p.astype(e.dtype), ema_params, params)
