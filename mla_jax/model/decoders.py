"""Future-prediction decoders: small transformers that read the backbone's last hidden states.

Each decoder has learned queries (one per output token) and ``num_layers`` pre-norm layers of
self-attention among the queries, cross-attention to the projected hidden states, and an MLP.
Only training uses them (post-training stage); inference never calls them.
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from mla_jax.layers import FlatDense


class DecoderLayer(nn.Module):
    width: int
    num_heads: int
    mlp_ratio: int = 4
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, memory: jax.Array, memory_mask: jax.Array):
        attn = lambda name: nn.MultiHeadDotProductAttention(
            num_heads=self.num_heads, dtype=self.dtype, name=name)
        h = nn.LayerNorm(dtype=self.dtype, name="norm_self")(x)
        x = x + attn("self_attn")(h, h)
        h = nn.LayerNorm(dtype=self.dtype, name="norm_cross")(x)
        mask = memory_mask[:, None, None, :]  # [B, 1, Q, Tm] broadcast over heads and queries
        x = x + attn("cross_attn")(h, memory, mask=mask)
        h = nn.LayerNorm(dtype=self.dtype, name="norm_mlp")(x)
        h = FlatDense(self.width * self.mlp_ratio, dtype=self.dtype, name="mlp_in")(h)
        h = FlatDense(self.width, dtype=self.dtype, name="mlp_out")(nn.gelu(h))
        return x + h, None


class QueryDecoder(nn.Module):
    """hidden: f32[B, T, d], hidden_mask: bool[B, T] -> f32[B, num_queries, out_dim]."""

    num_queries: int
    out_dim: int
    width: int = 256
    num_layers: int = 4
    num_heads: int = 4
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, hidden: jax.Array, hidden_mask: jax.Array) -> jax.Array:
        b = hidden.shape[0]
        memory = FlatDense(self.width, dtype=self.dtype, name="memory_proj")(hidden)
        queries = self.param(
            "queries", nn.initializers.normal(0.02), (self.num_queries, self.width), jnp.float32)
        x = jnp.broadcast_to(queries.astype(self.dtype), (b, self.num_queries, self.width))
        # Scanned over layers (parameters stacked on a leading axis): the layer is traced and
        # compiled once instead of num_layers times.
        layers = nn.scan(DecoderLayer, variable_axes={"params": 0}, split_rngs={"params": True},
                         in_axes=(nn.broadcast, nn.broadcast), length=self.num_layers)
        x, _ = layers(self.width, self.num_heads, dtype=self.dtype, name="layers")(
            x, memory, hidden_mask)
        x = nn.LayerNorm(dtype=self.dtype, name="norm_out")(x)
        return FlatDense(self.out_dim, dtype=self.dtype, name="out")(x).astype(jnp.float32)


class FutureDecoders(nn.Module):
    """The three next-keyframe decoders.

    Returns ``image`` f32[B, P, p*p*3] (row-major patches), ``pc_centers`` f32[B, G, 3],
    ``pc_local`` f32[B, G, M, 3] (offsets from each centre) and ``tactile`` f32[B, A, 12].
    """

    num_patches: int
    patch_size: int
    num_groups: int
    group_size: int
    num_arms: int
    tactile_dim: int = 12
    width: int = 256
    num_layers: int = 4
    num_heads: int = 4
    dtype: jnp.dtype = jnp.float32

    def _decoder(self, name, num_queries, out_dim):
        return QueryDecoder(num_queries, out_dim, self.width, self.num_layers, self.num_heads,
                            self.dtype, name=name)

    @nn.compact
    def __call__(self, hidden: jax.Array, hidden_mask: jax.Array) -> dict[str, jax.Array]:
        b = hidden.shape[0]
        p = self.patch_size
        image = self._decoder("image", self.num_patches, p * p * 3)(hidden, hidden_mask)
        pc = self._decoder("point_cloud", self.num_groups, 3 + 3 * self.group_size)(
            hidden, hidden_mask)
        tactile = self._decoder("tactile", self.num_arms, self.tactile_dim)(hidden, hidden_mask)
        return {
            "image": image,
            "pc_centers": pc[..., :3],
            "pc_local": pc[..., 3:].reshape(b, self.num_groups, self.group_size, 3),
            "tactile": tactile,
        }
