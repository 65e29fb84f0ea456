"""One optimization step, pure, for ``jax.jit`` (with shardings from :mod:`.sharding`)."""
from __future__ import annotations

import functools

import jax
import optax

from mla_jax.training.objective import TrainModules, compute_losses
from mla_jax.training.state import TrainState, ema_decay_at, update_ema


def train_step(modules: TrainModules, tx: optax.GradientTransformation, state: TrainState, batch):
    """-> (new state, metrics: loss parts, grad_norm, learning-rate-free scalars)."""
    rng = jax.random.fold_in(jax.random.wrap_key_data(state.rng), state.step)
    grad_fn = jax.value_and_grad(functools.partial(compute_losses, modules), has_aux=True)
    (_, metrics), grads = grad_fn(state.params, batch, rng)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics = dict(metrics, grad_norm=optax.global_norm(grads))
    ema = state.ema_params
    if ema is not None:
        ema = update_ema(ema, params, ema_decay_at(state.step, float(modules.config.optimizer.get("ema_decay", 0.0))))
    return state.replace(step=state.step + 1, params=params, opt_state=opt_state, ema_params=ema), metrics


def jit_train_step(modules: TrainModules, tx, state_shardings=None, batch_shardings=None):
    """``jax.jit`` of :func:`train_step` with the state donated; shardings optional."""
    fn = functools.partial(train_step, modules, tx)
    if state_shardings is None:
        return jax.jit(fn, donate_argnums=(0,))
    return jax.jit(fn, in_shardings=(state_shardings, batch_shardings),
                   out_shardings=(state_shardings, None), donate_argnums=(0,))
