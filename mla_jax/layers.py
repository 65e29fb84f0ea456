"""Flax layers shared by the backbone, the tokenizers and the heads."""
from __future__ import annotations

import flax.linen as nn
import jax


class FlatDense(nn.Dense):
    """``nn.Dense`` (the same parameters and names) that runs its matmul on the inputs flattened
    to 2-D, ``[..., d] -> [prod(...), d]``.

    XLA:CPU runs the backward pass of a Dense over [B, T, d] inputs several times slower than the
    same maths on [B * T, d] (a SwiGLU MLP at the rig preset's shape: 96 -> 34 ms forward +
    backward; the whole rig backbone 834 -> 595 ms); the reshapes cost nothing.
    """

    @nn.compact
    def __call__(self, inputs: jax.Array) -> jax.Array:
        lead = inputs.shape[:-1]
        out = super().__call__(inputs.reshape((-1, inputs.shape[-1])))
        return out.reshape(lead + out.shape[-1:])
