"""MLP tokenizers for low-dimensional inputs: tactile (one token per arm) and robot state."""
from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from mla_jax.layers import FlatDense
from mla_jax.tokenizers._checks import check_input
from mla_jax.types import TACTILE_DIM_PER_ARM


class _MLP(nn.Module):
    """x: f32[..., C] -> f32[..., d]: Dense(d) -> GELU -> Dense(d)."""

    d_model: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = FlatDense(self.d_model, dtype=self.dtype, param_dtype=self.param_dtype, name="fc1")(x.astype(self.dtype))
        x = nn.gelu(x)
        return FlatDense(self.d_model, dtype=self.dtype, param_dtype=self.param_dtype, name="fc2")(x)


class TactileTokenizer(nn.Module):
    """tactile: f32[B, A, 12] (two pads x 6 values, see ``mla_jax.types``) -> f32[B, A, d_model].

    One token per arm; the same MLP (12 -> d -> d) is shared by the arms.
    """

    d_model: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, tactile: jax.Array) -> jax.Array:
        tactile = check_input("tactile", tactile, rank=3, last=TACTILE_DIM_PER_ARM, layout="[B, A, 12]")
        return _MLP(self.d_model, self.dtype, self.param_dtype, name="mlp")(tactile)


class StateTokenizer(nn.Module):
    """state: f32[B, S] (normalized proprioception, arms concatenated) -> f32[B, 1, d_model]."""

    d_model: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, state: jax.Array) -> jax.Array:
        state = check_input("state", state, rank=2, layout="[B, S]")
        return _MLP(self.d_model, self.dtype, self.param_dtype, name="mlp")(state)[:, None, :]
