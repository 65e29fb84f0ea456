"""Training-only heads on the backbone's features: the contrastive projection heads (one MLP per
modality, d -> d -> 256, then L2-normalized) and the auxiliary object-position readout."""
from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from mla_jax.layers import FlatDense

CONTRASTIVE_MODALITIES = ("image", "point_cloud", "tactile")


def l2_normalize(x: jax.Array, eps: float = 1e-6) -> jax.Array:
    """x / max(|x|, eps) along the last axis, with a finite gradient at x = 0.

    (``jnp.linalg.norm`` has a NaN gradient at 0, which absent-modality tokens can hit exactly.)
    """
    return x * jax.lax.rsqrt(jnp.maximum(jnp.sum(jnp.square(x), axis=-1, keepdims=True), eps * eps))


class ProjectionHead(nn.Module):
    """tokens: f32[B, T, d] -> unit-norm features f32[B, T, out_dim]."""

    hidden_dim: int
    out_dim: int = 256
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, tokens: jax.Array) -> jax.Array:
        x = FlatDense(self.hidden_dim, dtype=self.dtype, name="fc1")(tokens)
        x = nn.relu(x)
        x = FlatDense(self.out_dim, dtype=self.dtype, name="fc2")(x).astype(jnp.float32)
        return l2_normalize(x)


class ContrastiveHeads(nn.Module):
    """A :class:`ProjectionHead` per modality, applied to that modality's block-k features.

    features: dict name -> f32[B, T, d] for names in ``modalities``; returns the same keys.
    """

    hidden_dim: int
    out_dim: int = 256
    modalities: Sequence[str] = CONTRASTIVE_MODALITIES
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, features: dict[str, jax.Array]) -> dict[str, jax.Array]:
        missing = [m for m in self.modalities if m not in features]
        if missing:
            raise KeyError(f"contrastive heads need features for {missing}, got {sorted(features)}")
        return {
            m: ProjectionHead(self.hidden_dim, self.out_dim, self.dtype, name=m)(features[m])
            for m in self.modalities
        }


class ObjectPositionHead(nn.Module):
    """Reads the task objects' positions off the backbone's last hidden states (an auxiliary
    training loss: the policy's inputs do not change and evaluation never runs it).

    One learned query per object attends over the real tokens (softmax of query . token / sqrt(d),
    absent tokens masked), and a two-layer MLP maps the pooled feature to xyz.
    hidden: f32[B, T, d]; mask: bool[B, T] -> f32[B, num_objects, 3].
    """

    num_objects: int
    hidden_dim: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, hidden: jax.Array, mask: jax.Array) -> jax.Array:
        d = hidden.shape[-1]
        queries = self.param("queries", nn.initializers.normal(stddev=0.02), (self.num_objects, d))
        hidden = hidden.astype(jnp.float32)
        scores = jnp.einsum("od,btd->bot", queries, hidden) / jnp.sqrt(jnp.float32(d))
        scores = jnp.where(mask[:, None, :], scores, jnp.finfo(jnp.float32).min)
        pooled = jnp.einsum("bot,btd->bod", jax.nn.softmax(scores, axis=-1), hidden)
        x = nn.gelu(FlatDense(self.hidden_dim, dtype=self.dtype, name="fc1")(pooled.astype(self.dtype)))
        return FlatDense(3, dtype=self.dtype, name="fc2")(x).astype(jnp.float32)
