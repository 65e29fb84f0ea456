"""Gaussian diffusion for the action head: noise schedules, q_sample, DDPM / DDIM steps, samplers.

Pure functions over a :class:`DiffusionSchedule` of arrays; nothing here knows about Flax.

Conventions (matching diffusers' ``DDPMScheduler`` / ``DDIMScheduler`` and the IDDPM code the
official MLA implementation uses):

* ``alphas_cumprod[t]`` is the signal fraction ``abar_t`` of timestep ``t`` in ``0..T-1``;
  ``x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) eps``.
* A step goes from ``t`` to ``t_prev < t``; ``t_prev = -1`` means "past the last step", whose
  ``abar`` is ``final_alpha_cumprod`` (1.0, diffusers' ``set_alpha_to_one=True`` default and the
  value IDDPM's ``alphas_cumprod_prev`` prepends, so both reference samplers agree).
* DDIM timesteps use diffusers' "leading" spacing: ``arange(n) * (T // n)`` in descending order;
  each step's previous timestep is the next entry (diffusers computes ``t - T // n``, the same
  numbers for this spacing). IDDPM's ``ddim{n}`` respacing instead picks the stride whose
  ``range(0, T, stride)`` has exactly n elements: identical for n = 4 with T = 100
  ({75, 50, 25, 0}), different for n = 8 (IDDPM strides by 13, diffusers by 12).
  ``ddim_timesteps(..., spacing='iddpm')`` reproduces the official code's choice. ``'trailing'``
  (diffusers' ``round(arange(T, 0, -T / n)) - 1``, {99, 74, 49, 24} for n = 4) starts at the last
  training timestep, where x_t is nearly pure noise as the sampler's start assumes; "leading"
  starts at t = 75, whose abar is still 0.15 (Lin et al. 2024, "Common Diffusion Noise Schedules
  and Sample Steps are Flawed").
* The denoiser's output is one of diffusers' ``prediction_type`` s: ``'epsilon'`` (the noise, the
  official code's choice), ``'sample'`` (the clean actions ``x_0``) or ``'v_prediction'``
  (``v = sqrt(abar) eps - sqrt(1 - abar) x_0``). :func:`split_prediction` turns any of them into
  the pair ``(x_0, eps)`` the samplers use; ``clip_sample`` clips ``x_0`` to [-1, 1] (actions are
  normalized to that range) and, as diffusers does, leaves the ``eps`` taken from the raw output.
  With n = 4 steps an epsilon denoiser's errors at t = 75 and 25 are divided by ``sqrt(abar)``
  on their way into ``x_0``; a sample denoiser's are not, which is why the rig's policies use it.
"""
from __future__ import annotations

import math
from typing import Callable

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

BETA_SCHEDULES = ("squaredcos_cap_v2", "linear")
SAMPLE_METHODS = ("ddim", "ddpm")
TIMESTEP_SPACINGS = ("leading", "trailing", "iddpm")
PREDICTION_TYPES = ("epsilon", "sample", "v_prediction")


@flax.struct.dataclass
class DiffusionSchedule:
    """Per-timestep constants of a discrete diffusion process with T steps.

    betas, alphas, alphas_cumprod, sqrt_alphas_cumprod, sqrt_one_minus_alphas_cumprod: f32[T].
    final_alpha_cumprod: f32[] (``abar`` after the last reverse step).
    """

    betas: jax.Array
    alphas: jax.Array
    alphas_cumprod: jax.Array
    sqrt_alphas_cumprod: jax.Array
    sqrt_one_minus_alphas_cumprod: jax.Array
    final_alpha_cumprod: jax.Array
    num_train_steps: int = flax.struct.field(pytree_node=False, default=100)


def _alpha_bar_cosine(t: float) -> float:
    return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2


def make_betas(num_train_steps: int, beta_schedule: str, max_beta: float = 0.999,
               beta_start: float = 1e-4, beta_end: float = 2e-2) -> np.ndarray:
    """betas: f64[T] for 'squaredcos_cap_v2' (IDDPM ``betas_for_alpha_bar``) or 'linear'."""
    if beta_schedule == "squaredcos_cap_v2":
        # Computed in float64 Python math, as IDDPM and diffusers do, before the cast to float32.
        t = num_train_steps
        return np.array(
            [min(1.0 - _alpha_bar_cosine((i + 1) / t) / _alpha_bar_cosine(i / t), max_beta) for i in range(t)],
            np.float64,
        )
    if beta_schedule == "linear":
        # diffusers builds the linear schedule directly in float32.
        return np.linspace(beta_start, beta_end, num_train_steps, dtype=np.float32).astype(np.float64)
    raise ValueError(f"beta_schedule must be one of {BETA_SCHEDULES}, got {beta_schedule!r}")


def make_schedule(num_train_steps: int = 100, beta_schedule: str = "squaredcos_cap_v2",
                  max_beta: float = 0.999, *, beta_start: float = 1e-4, beta_end: float = 2e-2,
                  final_alpha_cumprod: float | None = 1.0) -> DiffusionSchedule:
    """Builds the schedule. ``final_alpha_cumprod=None`` uses ``alphas_cumprod[0]`` instead of 1.0
    (diffusers' ``set_alpha_to_one=False``)."""
    if not isinstance(num_train_steps, (int, np.integer)) or num_train_steps < 1:
        raise ValueError(f"num_train_steps must be a positive int, got {num_train_steps!r}")
    if not 0.0 < max_beta <= 1.0:
        raise ValueError(f"max_beta must be in (0, 1], got {max_beta}")
    betas = make_betas(int(num_train_steps), beta_schedule, max_beta, beta_start, beta_end).astype(np.float32)
    alphas = (1.0 - betas).astype(np.float32)
    # Cumulative product in float32, the precision diffusers' torch.cumprod uses on float32 tensors.
    alphas_cumprod = np.cumprod(alphas, dtype=np.float32)
    final = alphas_cumprod[0] if final_alpha_cumprod is None else np.float32(final_alpha_cumprod)
    return DiffusionSchedule(
        betas=jnp.asarray(betas),
        alphas=jnp.asarray(alphas),
        alphas_cumprod=jnp.asarray(alphas_cumprod),
        sqrt_alphas_cumprod=jnp.asarray(np.sqrt(alphas_cumprod)),
        sqrt_one_minus_alphas_cumprod=jnp.asarray(np.sqrt(1.0 - alphas_cumprod)),
        final_alpha_cumprod=jnp.asarray(final, jnp.float32),
        num_train_steps=int(num_train_steps),
    )


def _broadcast_like(values: jax.Array, x: jax.Array) -> jax.Array:
    """values: f32[B] or f32[] -> broadcastable against x: f32[B, ...]."""
    values = jnp.asarray(values)
    return values.reshape(values.shape + (1,) * (x.ndim - values.ndim))


def _alpha_cumprod_at(schedule: DiffusionSchedule, t: jax.Array) -> jax.Array:
    """abar at integer timesteps t (any shape); t < 0 gives final_alpha_cumprod."""
    t = jnp.asarray(t, jnp.int32)
    safe = jnp.clip(t, 0, schedule.num_train_steps - 1)
    return jnp.where(t >= 0, schedule.alphas_cumprod[safe], schedule.final_alpha_cumprod)


def q_sample(schedule: DiffusionSchedule, x0: jax.Array, t: jax.Array, noise: jax.Array) -> jax.Array:
    """Forward process. x0, noise: f32[B, ...]; t: i32[B] -> x_t: f32[B, ...]."""
    if x0.shape != noise.shape:
        raise ValueError(f"q_sample: x0 shape {x0.shape} != noise shape {noise.shape}")
    a = _broadcast_like(schedule.sqrt_alphas_cumprod[t], x0)
    s = _broadcast_like(schedule.sqrt_one_minus_alphas_cumprod[t], x0)
    return a * x0 + s * noise


def epsilon_loss(eps_pred: jax.Array, eps: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """Mean squared error of the noise prediction.

    eps_pred, eps: f32[B, H, D]; mask: bool[B, H] (False = padded action step, excluded) or None.
    Returns f32[]: the mean over unmasked (b, h, d) entries (0 when everything is masked).
    """
    if eps_pred.shape != eps.shape:
        raise ValueError(f"epsilon_loss: eps_pred shape {eps_pred.shape} != eps shape {eps.shape}")
    sq = jnp.square(eps_pred.astype(jnp.float32) - eps.astype(jnp.float32))
    if mask is None:
        return jnp.mean(sq)
    if mask.shape != eps.shape[: mask.ndim]:
        raise ValueError(f"epsilon_loss: mask shape {mask.shape} does not prefix eps shape {eps.shape}")
    w = _broadcast_like(mask.astype(jnp.float32), sq)
    w = jnp.broadcast_to(w, sq.shape)
    return jnp.sum(sq * w) / jnp.maximum(jnp.sum(w), 1.0)


def ddim_timesteps(num_train_steps: int, num_steps: int, spacing: str = "leading") -> np.ndarray:
    """Descending sampling timesteps, i32[num_steps]; T = 100, n = 4 gives [75, 50, 25, 0]."""
    if not 1 <= num_steps <= num_train_steps:
        raise ValueError(f"num_steps must be in [1, {num_train_steps}], got {num_steps}")
    if spacing == "leading":
        ts = np.arange(num_steps) * (num_train_steps // num_steps)
    elif spacing == "trailing":
        ts = (np.round(np.arange(num_train_steps, 0, -num_train_steps / num_steps)) - 1)[::-1]
    elif spacing == "iddpm":
        # IDDPM's space_timesteps("ddim{n}"): the smallest stride giving exactly n steps.
        for stride in range(1, num_train_steps + 1):
            if len(range(0, num_train_steps, stride)) == num_steps:
                ts = np.arange(0, num_train_steps, stride)
                break
        else:
            raise ValueError(f"no integer stride gives exactly {num_steps} of {num_train_steps} steps")
    else:
        raise ValueError(f"spacing must be one of {TIMESTEP_SPACINGS}, got {spacing!r}")
    return ts[::-1].astype(np.int32).copy()


def _previous_timesteps(ts: np.ndarray) -> np.ndarray:
    return np.concatenate([ts[1:], [-1]]).astype(np.int32)


def predict_x0(schedule: DiffusionSchedule, x_t: jax.Array, eps: jax.Array, t: jax.Array) -> jax.Array:
    """x0 implied by an epsilon prediction at timestep t (i32[] or i32[B])."""
    return split_prediction(schedule, x_t, eps, t, "epsilon")[0]


def check_prediction_type(prediction_type: str) -> None:
    if prediction_type not in PREDICTION_TYPES:
        raise ValueError(f"prediction_type must be one of {PREDICTION_TYPES}, got {prediction_type!r}")


def split_prediction(schedule: DiffusionSchedule, x_t: jax.Array, output: jax.Array, t: jax.Array,
                     prediction_type: str = "epsilon", clip_sample: bool = False) -> tuple[jax.Array, jax.Array]:
    """``(x0, eps)`` implied by a denoiser output at timestep t (i32[] or i32[B]); x_t, output: f32[B, ...].

    ``clip_sample`` clips x0 to [-1, 1] after eps is taken from the raw output (diffusers' DDIM with
    ``use_clipped_model_output=False``).
    """
    check_prediction_type(prediction_type)
    a_t = _broadcast_like(_alpha_cumprod_at(schedule, t), x_t)
    sa, sb = jnp.sqrt(a_t), jnp.sqrt(1.0 - a_t)
    if prediction_type == "epsilon":
        eps, x0 = output, (x_t - sb * output) / sa
    elif prediction_type == "sample":
        x0, eps = output, (x_t - sa * output) / sb
    else:
        x0, eps = sa * x_t - sb * output, sa * output + sb * x_t
    if clip_sample:
        x0 = jnp.clip(x0, -1.0, 1.0)
    return x0, eps


def training_target(schedule: DiffusionSchedule, x0: jax.Array, eps: jax.Array, t: jax.Array,
                    prediction_type: str = "epsilon") -> jax.Array:
    """What the denoiser learns to output for ``x_t = q_sample(x0, t, eps)``. x0, eps: f32[B, ...]; t: i32[B]."""
    check_prediction_type(prediction_type)
    if prediction_type == "epsilon":
        return eps
    if prediction_type == "sample":
        return x0
    a = _broadcast_like(schedule.sqrt_alphas_cumprod[t], x0)
    s = _broadcast_like(schedule.sqrt_one_minus_alphas_cumprod[t], x0)
    return a * eps - s * x0


def ddim_step(schedule: DiffusionSchedule, x_t: jax.Array, output: jax.Array, t: jax.Array,
              t_prev: jax.Array, prediction_type: str = "epsilon", clip_sample: bool = False) -> jax.Array:
    """Deterministic DDIM update (eta = 0). x_t, output: f32[B, ...]; t, t_prev: i32[] or i32[B].

    ``output`` is the denoiser's prediction of kind ``prediction_type`` (see :func:`split_prediction`).
    """
    a_prev = _broadcast_like(_alpha_cumprod_at(schedule, t_prev), x_t)
    x0, eps = split_prediction(schedule, x_t, output, t, prediction_type, clip_sample)
    return jnp.sqrt(a_prev) * x0 + jnp.sqrt(1.0 - a_prev) * eps


def ddpm_posterior(schedule: DiffusionSchedule, x_t: jax.Array, output: jax.Array, t: jax.Array,
                   t_prev: jax.Array | None = None, prediction_type: str = "epsilon",
                   clip_sample: bool = False) -> tuple[jax.Array, jax.Array]:
    """Mean and fixed-small variance of q(x_{t_prev} | x_t, x0_hat); t_prev defaults to t - 1.

    ``output`` is the denoiser's prediction of kind ``prediction_type``. Returns (mean f32[B, ...],
    variance broadcastable to x_t). The variance is 0 at t = 0, where the reverse step adds no
    noise (diffusers and IDDPM alike).
    """
    t = jnp.asarray(t, jnp.int32)
    t_prev = t - 1 if t_prev is None else jnp.asarray(t_prev, jnp.int32)
    a_t = _broadcast_like(_alpha_cumprod_at(schedule, t), x_t)
    a_prev = _broadcast_like(_alpha_cumprod_at(schedule, t_prev), x_t)
    beta = 1.0 - a_t / a_prev
    x0, _ = split_prediction(schedule, x_t, output, t, prediction_type, clip_sample)
    mean = (jnp.sqrt(a_prev) * beta / (1.0 - a_t)) * x0 + (jnp.sqrt(1.0 - beta) * (1.0 - a_prev) / (1.0 - a_t)) * x_t
    var = jnp.maximum((1.0 - a_prev) / (1.0 - a_t) * beta, 1e-20)
    var = jnp.where(_broadcast_like(t, x_t) > 0, var, 0.0)
    return mean, var


def ddpm_step(schedule: DiffusionSchedule, x_t: jax.Array, output: jax.Array, t: jax.Array, noise: jax.Array,
              t_prev: jax.Array | None = None, prediction_type: str = "epsilon",
              clip_sample: bool = False) -> jax.Array:
    """Ancestral DDPM update with the fixed-small posterior variance; noise: f32 like x_t."""
    mean, var = ddpm_posterior(schedule, x_t, output, t, t_prev, prediction_type, clip_sample)
    return mean + jnp.sqrt(var) * noise


def rows_have_keys(rng: jax.Array) -> bool:
    """Whether ``rng`` holds one PRNG key per batch row (u32[B, 2] or a typed key[B]) rather
    than one key for the whole batch."""
    typed = jax.dtypes.issubdtype(rng.dtype, jax.dtypes.prng_key)
    return rng.ndim == (1 if typed else 2)


def split_rng(rng: jax.Array, num: int) -> jax.Array:
    """``num`` keys from ``rng`` ([num, ...]); per-row keys are split row by row ([num, B, ...])."""
    if rows_have_keys(rng):
        return jnp.swapaxes(jax.vmap(lambda k: jax.random.split(k, num))(rng), 0, 1)
    return jax.random.split(rng, num)


def gaussian(rng: jax.Array, shape: tuple, dtype=jnp.float32) -> jax.Array:
    """Standard normal noise of ``shape`` [B, ...]; with per-row keys row b comes from key b alone,
    so a row's noise does not depend on which other rows share the batch."""
    if rows_have_keys(rng):
        if rng.shape[0] != shape[0]:
            raise ValueError(f"{rng.shape[0]} per-row keys for a batch of {shape[0]} rows")
        return jax.vmap(lambda k: jax.random.normal(k, tuple(shape[1:]), dtype))(rng)
    return jax.random.normal(rng, shape, dtype)


def sample(denoise_fn: Callable[[jax.Array, jax.Array], jax.Array], schedule: DiffusionSchedule,
           x_T: jax.Array, num_steps: int, method: str = "ddim", rng: jax.Array | None = None,
           spacing: str = "leading", prediction_type: str = "epsilon", clip_sample: bool = False) -> jax.Array:
    """Runs the reverse process from x_T: f32[B, ...] over ``ddim_timesteps(T, num_steps, spacing)``.

    ``denoise_fn(x_t f32[B, ...], t i32[B]) -> f32[B, ...]`` (a prediction of kind
    ``prediction_type``) must be traceable. The loop is a ``lax.scan`` over the static timestep
    list; ``num_steps``, ``method``, ``spacing``, ``prediction_type`` and ``clip_sample`` are static.
    DDPM needs ``rng`` (fresh noise per step; one key, or one per row); with ``num_steps < T`` it is
    the respaced ancestral sampler (each step's posterior spans t -> next timestep).
    """
    if method not in SAMPLE_METHODS:
        raise ValueError(f"method must be one of {SAMPLE_METHODS}, got {method!r}")
    if method == "ddpm" and rng is None:
        raise ValueError("method='ddpm' needs an rng for the per-step noise")
    check_prediction_type(prediction_type)
    ts = ddim_timesteps(schedule.num_train_steps, num_steps, spacing)
    ts_prev = _previous_timesteps(ts)
    batch = x_T.shape[0]
    keys = split_rng(rng, num_steps) if rng is not None else jnp.zeros((num_steps, 2), jnp.uint32)
    kind = dict(prediction_type=prediction_type, clip_sample=clip_sample)

    def body(x, inputs):
        t, t_prev, key = inputs
        output = denoise_fn(x, jnp.full((batch,), t, jnp.int32))
        if method == "ddim":
            x = ddim_step(schedule, x, output, t, t_prev, **kind)
        else:
            x = ddpm_step(schedule, x, output, t, gaussian(key, x.shape, x.dtype), t_prev, **kind)
        return x, None

    x, _ = jax.lax.scan(body, x_T, (jnp.asarray(ts), jnp.asarray(ts_prev), keys))
    return x
