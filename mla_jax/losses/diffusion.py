"""Diffusion objective: the denoiser's MSE at the noise-token positions, with r noise repeats per sample.

The backbone reads the noisy action chunk ``x_t = sqrt(abar_t) a_0 + sqrt(1 - abar_t) eps`` and
predicts ``eps`` (the paper's choice), the clean chunk ``a_0`` or ``v``, as the policy's
``prediction_type`` says (:func:`diffusion_target`). Each sample is seen ``r`` times per step
with independent ``(t, eps)`` (the official code's ``repeated_diffusion_steps = 4``). The noise comes as ``r * B`` copy-major rows;
the objective either runs the r noisy suffixes on one shared prefix pass (the default, see
``mla_jax.training.objective``) or tiles the whole batch r times (:func:`tile_batch`).
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from mla_jax.model.diffusion import DiffusionSchedule, q_sample, training_target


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


def diffusion_target(schedule: DiffusionSchedule, actions: jax.Array, noised: NoisedActions, repeats: int,
                     prediction_type: str = "epsilon") -> jax.Array:
    """The denoiser's regression target for ``noised`` (from :func:`noise_actions` with ``repeats``).

    actions: f32[B, H, D] the clean (normalized) chunks -> f32[r*B, H, D], copy-major.
    """
    if prediction_type == "epsilon":  # the common case needs no x0 copies
        return noised.noise
    a0 = tile_batch(actions.astype(jnp.float32), repeats)
    return training_target(schedule, a0, noised.noise, noised.timesteps, prediction_type)


def diffusion_loss(prediction: jax.Array, target: jax.Array, action_mask: jax.Array) -> jax.Array:
    """Mean squared error of the denoiser's prediction over the valid action steps.

    prediction, target: f32[B, H, D]; action_mask: bool[B, H] (False past an episode's end).
    Averages over every (valid step, action dim) element; 0 when no step is valid.
    """
    if prediction.shape != target.shape:
        raise ValueError(f"prediction shape {prediction.shape} != target shape {target.shape}")
    if action_mask.shape != target.shape[:2]:
        raise ValueError(f"action_mask must be {target.shape[:2]}, got {action_mask.shape}")
    err = jnp.square(prediction.astype(jnp.float32) - target.astype(jnp.float32))
    w = action_mask.astype(jnp.float32)[..., None]
    count = jnp.sum(w) * target.shape[-1]
    return jnp.sum(err * w) / jnp.maximum(count, 1.0)
