"""Diffusion objective: epsilon MSE at the noise-token positions, with r noise repeats per sample.

The backbone reads the noisy action chunk ``x_t = sqrt(abar_t) a_0 + sqrt(1 - abar_t) eps`` and
predicts ``eps``. Each sample is seen ``r`` times per step with independent ``(t, eps)`` (the
official code's ``repeated_diffusion_steps = 4``). The noise comes as ``r * B`` copy-major rows;
the objective either runs the r noisy suffixes on one shared prefix pass (the default, see
``mla_jax.training.objective``) or tiles the whole batch r times (:func:`tile_batch`).
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from mla_jax.model.diffusion import DiffusionSchedule, q_sample


def tile_batch(tree: Any, repeats: int) -> Any:
    """Tiles every array leaf of ``tree`` along axis 0: ``x: [B, ...] -> [r * B, ...]``.

    Copy ``k`` of sample ``b`` sits at row ``k * B + b``, so ``[:B]`` is the untiled batch.
    """
    if repeats < 1:
        raise ValueError(f"diffusion repeats must be >= 1, got {repeats}")
    if repeats == 1:
        return tree
    return jax.tree.map(lambda x: jnp.concatenate([x] * repeats, axis=0), tree)


class NoisedActions(NamedTuple):
    noisy_actions: jax.Array  # f32[r*B, H, D]
    noise: jax.Array  # f32[r*B, H, D], the epsilon target
    timesteps: jax.Array  # i32[r*B]


def noise_actions(
    rng: jax.Array, schedule: DiffusionSchedule, actions: jax.Array, repeats: int = 4
) -> NoisedActions:
    """Draws ``t ~ U{0..T-1}`` and ``eps ~ N(0, I)`` independently for each of ``r`` copies.

    schedule: the DDPM schedule; actions: f32[B, H, D] (already normalized). Returns the tiled
    ``x_t``, ``eps`` and ``t`` with ``r * B`` rows (copy-major, as in :func:`tile_batch`).
    """
    if actions.ndim != 3:
        raise ValueError(f"actions must be [B, H, D], got shape {actions.shape}")
    a0 = tile_batch(actions, repeats)
    t_rng, e_rng = jax.random.split(rng)
    t = jax.random.randint(t_rng, (a0.shape[0],), 0, schedule.num_train_steps, dtype=jnp.int32)
    eps = jax.random.normal(e_rng, a0.shape, dtype=jnp.float32)
    return NoisedActions(q_sample(schedule, a0.astype(jnp.float32), t, eps), eps, t)


def diffusion_loss(eps_pred: jax.Array, eps: jax.Array, action_mask: jax.Array) -> jax.Array:
    """Mean squared epsilon error over the valid action steps.

    eps_pred, eps: f32[B, H, D]; action_mask: bool[B, H] (False past an episode's end).
    Averages over every (valid step, action dim) element; 0 when no step is valid.
    """
    if eps_pred.shape != eps.shape:
        raise ValueError(f"eps_pred shape {eps_pred.shape} != eps shape {eps.shape}")
    if action_mask.shape != eps.shape[:2]:
        raise ValueError(f"action_mask must be {eps.shape[:2]}, got {action_mask.shape}")
    err = jnp.square(eps_pred.astype(jnp.float32) - eps.astype(jnp.float32))
    w = action_mask.astype(jnp.float32)[..., None]
    count = jnp.sum(w) * eps.shape[-1]
    return jnp.sum(err * w) / jnp.maximum(count, 1.0)
