"""Point-cloud tokenizer: stacked FPS + kNN + shared linear + max-pool blocks (Lift3D / Point-PN style).

Each block picks centres by farthest point sampling among the previous block's centres (the
raw points for the first block), groups each centre's k nearest of them, and encodes every
neighbour from

  * its offset to the centre, normalised per group (so the linear layer sees the local shape,
    not the object's size or place),
  * its own feature from the previous block, and the centre's feature (which carry absolute
    position: the first features are a linear embedding of the world coordinates),

with one shared linear layer + ReLU, max-pooled over the k neighbours and layer-normalised.
The linear layer is stored as its three blocks (``stage{i}_local`` with the bias,
``stage{i}_neighbor``, ``stage{i}_center``) so the feature blocks run once per point.
A last linear layer maps the final block's features to ``d_model``. Sampling and grouping
use integer indices computed under ``stop_gradient``; gradients reach every linear layer and
the input points through the gathered coordinates.
"""
from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

from mla_jax.geometry import farthest_point_sample, gather_points, knn
from mla_jax.layers import FlatDense
from mla_jax.tokenizers._checks import check_input

_LOCAL_NORMS = ("radius", "axis_max", "none")
_EPS = 1e-6


def point_stages(num_tokens: int, k: tuple[int, int, int] = (32, 32, 16)) -> tuple[tuple[int, int], ...]:
    """The default three-block schedule for ``num_tokens`` tokens: centres (2T, T, T) with the given k.

    ``point_stages(256)`` is the paper-sized ``((512, 32), (256, 32), (256, 16))`` for 1024 points;
    ``point_stages(16, (8, 8, 8))`` suits a 128-point test cloud.
    """
    return ((2 * num_tokens, k[0]), (num_tokens, k[1]), (num_tokens, k[2]))


def normalize_local(local: jax.Array, mode: str) -> jax.Array:
    """Per-group scale normalisation of neighbour offsets. local: f32[B, S, k, 3] -> same shape.

    ``radius``: divide by the group's largest offset norm (offsets land in the unit ball).
    ``axis_max``: divide each axis by the group's largest |offset| on that axis (Point-PN "scan").
    ``none``: unchanged. Degenerate groups (all offsets 0) stay 0 (the scale is clamped at 1e-6).
    The scale is a constant for gradients (it is a max over the group, whose gradient would
    reach a single point).
    """
    if mode == "radius":
        scale = jnp.max(jnp.linalg.norm(local, axis=-1, keepdims=True), axis=-2, keepdims=True)
    elif mode == "axis_max":
        scale = jnp.max(jnp.abs(local), axis=-2, keepdims=True)
    elif mode == "none":
        return local
    else:
        raise ValueError(f"local_norm must be one of {_LOCAL_NORMS}, got {mode!r}")
    return local / jnp.maximum(lax.stop_gradient(scale), _EPS)


class PointCloudTokenizer(nn.Module):
    """points: f32[B, N, 3] world frame -> (tokens f32[B, T, d_model], centers f32[B, T, 3]).

    Attributes:
      d_model: token width.
      num_tokens: T, must equal the last block's number of centres.
      stages: per block ``(num_centres, k)``; centres are sampled from the previous block's
        centres (N raw points for the first), so each count must not exceed the previous one,
        and k must not exceed the previous count.
      widths: per block feature width of the shared linear layer.
      embed_dim: width of the first per-point embedding of the world coordinates.
      local_norm: ``radius`` | ``axis_max`` | ``none``, see ``normalize_local``.

    ``centers`` are the last block's centres in world coordinates (the input frame), in FPS
    order; token t sits at ``centers[:, t]``.
    """

    d_model: int
    num_tokens: int = 256
    stages: tuple[tuple[int, int], ...] = ((512, 32), (256, 32), (256, 16))
    widths: tuple[int, ...] = (128, 256, 512)
    embed_dim: int = 64
    local_norm: str = "radius"
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    def _check_config(self, num_points: int) -> None:
        if not self.stages:
            raise ValueError("stages must list at least one (num_centres, k) block")
        if len(self.widths) != len(self.stages):
            raise ValueError(f"widths {self.widths} must have one entry per stage {self.stages}")
        if self.stages[-1][0] != self.num_tokens:
            raise ValueError(
                f"the last stage has {self.stages[-1][0]} centres but num_tokens={self.num_tokens}; "
                f"stages={self.stages} (point_stages(num_tokens) builds a consistent schedule)"
            )
        if self.local_norm not in _LOCAL_NORMS:
            raise ValueError(f"local_norm must be one of {_LOCAL_NORMS}, got {self.local_norm!r}")
        available = num_points
        for i, (s, k) in enumerate(self.stages):
            if not 0 < s <= available or not 0 < k <= available:
                raise ValueError(
                    f"stage {i} {(s, k)} needs 0 < centres <= {available} and 0 < k <= {available} "
                    f"(points shape [B, {num_points}, 3], stages={self.stages})"
                )
            available = s

    @nn.compact
    def __call__(self, points: jax.Array) -> tuple[jax.Array, jax.Array]:
        points = check_input("points", points, rank=3, last=3, layout="[B, N, 3]")
        self._check_config(points.shape[1])
        def dense(width, name, use_bias=True):
            return FlatDense(width, use_bias=use_bias, dtype=self.dtype, param_dtype=self.param_dtype, name=name)

        xyz = points.astype(jnp.float32)
        feats = dense(self.embed_dim, "embed")(xyz.astype(self.dtype))
        for i, ((num_centres, k), width) in enumerate(zip(self.stages, self.widths)):
            frozen = lax.stop_gradient(xyz)
            center_idx = farthest_point_sample(frozen, num_centres)
            centers = gather_points(xyz, center_idx)  # [B, S, 3]
            nbr_idx, _ = knn(gather_points(frozen, center_idx), frozen, k)  # [B, S, k]
            local = normalize_local(gather_points(xyz, nbr_idx) - centers[:, :, None, :], self.local_norm)
            # One linear layer of concat[local, neighbour feature, centre feature], applied as
            # the sum of its three blocks: the feature blocks act on each point once, before
            # gathering, instead of on all S * k gathered copies (k times fewer FLOPs, same map).
            # ReLU is nondecreasing, so max_k relu(x_k + c) = relu(max_k x_k + c): the centre
            # term and the activation are applied after pooling, on S rows instead of S * k.
            from_local = dense(width, f"stage{i}_local")(local.astype(self.dtype))  # has the bias
            per_point = dense(width, f"stage{i}_neighbor", use_bias=False)(feats)  # [B, N_prev, width]
            per_center = dense(width, f"stage{i}_center", use_bias=False)(gather_points(feats, center_idx))
            pooled = jnp.max(from_local + gather_points(per_point, nbr_idx), axis=2)  # [B, S, width]
            h = nn.relu(pooled + per_center)
            feats = nn.LayerNorm(dtype=self.dtype, param_dtype=self.param_dtype, name=f"stage{i}_norm")(h)
            xyz = centers
        tokens = dense(self.d_model, "proj")(feats)
        return tokens, xyz
