"""The MLA policy: tokenizers + LLaMA backbone + diffusion action head in one token sequence.

Sequence (static layout, see :func:`token_layout`)::

    [BOS][pc x Tp][img x Ti][wrist x Ti][tac x A][text x L][state][t][x x H]
    |<------------------- prefix (P tokens) ----------------->|<- suffix ->|

* ``MLAConfig.point_position_embedding`` ('world' or 'hand') adds an embedding of each point
  token's centre (:class:`PointPositionEmbedder`) to the token; 'none' is the paper's tokenizer.
* Causal attention over the padding mask. A modality listed in ``config.modalities`` but absent
  for a sample (``*_present`` False) keeps its slots, filled with zero tokens and masked out;
  right-padded text tokens are masked out too. Modalities not in ``config.modalities`` have no
  slots at all. The wrist camera (``'wrist_image'``) is off by default; on, it has its own patch
  embedding (another camera, another projection, as Octo tokenizes each camera separately).
* RoPE positions count unmasked tokens: ``position = (number of real tokens before it)``. So
  padding and absent modalities leave the positions of everything after them unchanged, and a
  sample's output does not depend on how much padding its batch needed. Training and sampling
  use the same rule: the suffix starts at the number of real prefix tokens, which the sampler
  reads back from the prefix KV cache's mask.
* The denoiser's prediction (the noise by default, see ``MLAConfig.prediction_type``) is read at
  the x positions themselves (the official code's readout): ``final_layer(last_hidden[x slots])``.

Training sees each sample with r noisy suffixes (the diffusion repeats). The prefix, nearly all
of the sequence, cannot see the suffix (causal attention, the suffix comes last), so
:meth:`MLAPolicy.forward_shared` encodes it once into a KV cache and runs the r suffixes of a
sample packed in one row on that cache, read only (each attends to the real prefix tokens and to
its own tokens, with the same RoPE positions as in the full sequence): the same outputs and
gradients as ``__call__`` on the observation tiled r times, for ~1/r of the prefix work.
``__call__`` runs one full sequence per row (the reference, and the tiled training form).

Sampling encodes the prefix once into the KV cache and then re-runs only the ``1 + H`` suffix
tokens per DDIM step (:func:`sample_actions`); :func:`sample_actions_uncached` recomputes the
whole sequence each step and serves as the reference.
"""
from __future__ import annotations

import functools
import math
from typing import Any

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from mla_jax.layers import FlatDense
from mla_jax.model import diffusion
from mla_jax.model.config import MLAConfig
from mla_jax.model.llama import KVCache, Llama, RMSNorm, init_cache
from mla_jax.tokenizers import ImageTokenizer, PointCloudTokenizer, StateTokenizer, TactileTokenizer
from mla_jax.types import MODALITY_FLAGS, MODALITY_SPECS, Observation, observation_of

_BEFORE_TEXT = tuple(spec.name for spec in MODALITY_SPECS if not spec.after_text)
_AFTER_TEXT = tuple(spec.name for spec in MODALITY_SPECS if spec.after_text)
_LAYOUT_ORDER = ("bos",) + _BEFORE_TEXT + ("text",) + _AFTER_TEXT + ("timestep", "actions")
_XAVIER = nn.initializers.xavier_uniform()
_EMBED_INIT = nn.initializers.normal(stddev=0.02)


@flax.struct.dataclass
class PolicyOutput:
    """prediction: f32[B, H, D] the denoiser's output (the noise, the clean actions or v, as
    ``MLAConfig.prediction_type`` says); image/point/tactile_features: f32[B, Ti|Tp|A, d] from the backbone's
    ``block_hidden`` (the contrastive block); point_centers: f32[B, Tp, 3]; last_hidden:
    f32[B, T, d] (after the final norm, for the future decoders); token_mask: bool[B, T]."""

    prediction: jax.Array
    image_features: jax.Array
    point_features: jax.Array
    tactile_features: jax.Array
    point_centers: jax.Array
    last_hidden: jax.Array
    token_mask: jax.Array


def token_layout(config: MLAConfig) -> dict[str, tuple[int, int]]:
    """Static token index ranges ``name -> (start, stop)`` of the full sequence (empty when unused)."""
    sizes = {"bos": 1, "text": config.max_text_len, "timestep": 1, "actions": config.action_horizon}
    sizes.update({spec.name: config.num_tokens(spec.name) for spec in MODALITY_SPECS})
    layout, start = {}, 0
    for name in _LAYOUT_ORDER:
        layout[name] = (start, start + sizes[name])
        start += sizes[name]
    return layout


# ----------------------------------------------------------------------------------- validation

def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _expected_shapes(config: MLAConfig, b: int) -> dict[str, tuple[tuple[int, ...], str]]:
    """field -> (shape, dtype kind: 'f' float, 'i' integer, 'b' bool)."""
    shapes = {}
    for spec in MODALITY_SPECS:
        shapes[spec.name] = ((b,) + tuple(spec.sample_shape(config)), "f")
        shapes[spec.flag] = ((b,), "b")
    shapes.update({
        "text_tokens": ((b, config.max_text_len), "i"),
        "text_mask": ((b, config.max_text_len), "b"),
        "intrinsics": ((b, 3, 3), "f"),
        "extrinsics": ((b, 4, 4), "f"),
        "fingertip_pos": ((b, config.num_arms, 3), "f"),
    })
    return shapes


_KIND_NAMES = {"f": "floating", "i": "integer", "b": "bool"}
# The field each modality's tokenizer reads is named as the modality (types.MODALITY_FLAGS); a
# modality outside config.modalities is not checked.


def _kind_ok(dtype, kind: str) -> bool:
    if kind == "f":
        return jnp.issubdtype(dtype, jnp.floating)
    if kind == "i":
        return jnp.issubdtype(dtype, jnp.integer)
    return dtype == jnp.bool_


def validate_observation(observation: Observation, config: MLAConfig, *, check_values: bool = True) -> None:
    """Raises ``ValueError`` naming the field, the expected and the found shape/dtype/value.

    Shapes and dtypes are checked always; with ``check_values`` (and concrete arrays, i.e. outside
    ``jit``) also NaN/inf in the float inputs of present samples and text ids outside the vocabulary.
    """
    if not isinstance(observation, Observation):
        raise ValueError(f"observation must be mla_jax.types.Observation, got {type(observation).__name__}")
    b = np.shape(observation.image)[0] if np.ndim(observation.image) else None
    if b is None:
        raise ValueError(f"observation.image must have a leading batch axis, got shape {np.shape(observation.image)}")
    for field, (shape, kind) in _expected_shapes(config, b).items():
        if field in MODALITY_FLAGS and field not in config.modalities:
            continue
        value = getattr(observation, field)
        found_shape, found_dtype = tuple(np.shape(value)), jnp.result_type(value)
        if found_shape != shape:
            raise ValueError(f"observation.{field}: expected shape {shape}, found {found_shape}")
        if not _kind_ok(found_dtype, kind):
            raise ValueError(f"observation.{field}: expected a {_KIND_NAMES[kind]} dtype, found {found_dtype}")
    if not check_values:
        return
    for modality in config.modalities:
        field, present = modality, getattr(observation, MODALITY_FLAGS[modality])
        value = getattr(observation, field)
        if not (_is_concrete(value) and _is_concrete(present)):
            continue
        value, present = np.asarray(value, np.float32), np.asarray(present)
        bad = ~np.isfinite(value).reshape(b, -1).all(axis=1) & present
        if bad.any():
            raise ValueError(f"observation.{field}: NaN or inf in present sample(s) {np.flatnonzero(bad).tolist()}")
    tokens = observation.text_tokens
    if _is_concrete(tokens) and _is_concrete(observation.text_mask):
        tokens, mask = np.asarray(tokens), np.asarray(observation.text_mask)
        out_of_range = ((tokens < 0) | (tokens >= config.llama.vocab_size)) & mask
        if out_of_range.any():
            raise ValueError(f"observation.text_tokens: ids must be in [0, {config.llama.vocab_size}), found "
                             f"{tokens[out_of_range][:4].tolist()} at real (masked-in) positions")


def _check_kind(name: str, x, kind, label: str) -> None:
    if not jnp.issubdtype(jnp.result_type(x), kind):
        raise ValueError(f"{name}: expected {label} dtype, found {jnp.result_type(x)}")


def _validate_suffix(config: MLAConfig, noisy_actions, timesteps, batch: int) -> None:
    want = (batch, config.action_horizon, config.action_dim)
    if tuple(np.shape(noisy_actions)) != want:
        raise ValueError(f"noisy_actions: expected shape {want}, found {tuple(np.shape(noisy_actions))}")
    _check_kind("noisy_actions", noisy_actions, jnp.floating, "a floating")
    if tuple(np.shape(timesteps)) != (batch,):
        raise ValueError(f"timesteps: expected shape {(batch,)}, found {tuple(np.shape(timesteps))}")
    _check_kind("timesteps", timesteps, jnp.integer, "an integer")


def _validate_shared_suffix(config: MLAConfig, noisy_actions, timesteps, batch: int) -> None:
    shape = tuple(np.shape(noisy_actions))
    want = (config.action_horizon, config.action_dim)
    if len(shape) != 4 or shape[0] != batch or shape[2:] != want or shape[1] < 1:
        raise ValueError(f"noisy_actions: expected shape (B={batch}, r, {want[0]}, {want[1]}), found {shape}")
    _check_kind("noisy_actions", noisy_actions, jnp.floating, "a floating")
    if tuple(np.shape(timesteps)) != shape[:2]:
        raise ValueError(f"timesteps: expected shape {shape[:2]}, found {tuple(np.shape(timesteps))}")
    _check_kind("timesteps", timesteps, jnp.integer, "an integer")


# ----------------------------------------------------------------------------------- embedders

class ActionEmbedder(nn.Module):
    """actions: f32[B, H, D] -> f32[B, H, d]; Linear -> GELU(tanh) -> Linear (timm Mlp)."""

    d_model: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = FlatDense(self.d_model, dtype=self.dtype, kernel_init=_EMBED_INIT, name="fc1")(x)
        x = nn.gelu(x, approximate=True)
        return FlatDense(self.d_model, dtype=self.dtype, kernel_init=_EMBED_INIT, name="fc2")(x)


def timestep_embedding(t: jax.Array, dim: int = 256, max_period: float = 10000.0) -> jax.Array:
    """t: [B] -> f32[B, dim] = cat[cos(t w), sin(t w)], w_i = max_period^(-i / (dim / 2)) (DiT)."""
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    args = t.astype(jnp.float32)[:, None] * freqs[None]
    return jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)


def fourier_features(x: jax.Array, scale: float, num_frequencies: int) -> jax.Array:
    """x: f32[..., 3] -> f32[..., 3 (1 + 2 F)] = cat[u, sin(2^k pi u), cos(2^k pi u) for k < F], u = x / scale.

    NeRF's positional encoding: the octaves resolve positions finer than one smooth layer of the
    raw coordinates can (the finest period is 2 scale / 2^(F-1))."""
    u = x.astype(jnp.float32) / scale
    angles = jnp.pi * u[..., None, :] * (2.0 ** jnp.arange(num_frequencies, dtype=jnp.float32))[:, None]
    angles = angles.reshape(x.shape[:-1] + (-1,))
    return jnp.concatenate([u, jnp.sin(angles), jnp.cos(angles)], axis=-1)


class PointPositionEmbedder(nn.Module):
    """positions: f32[B, T, 3] metres -> f32[B, T, d]: Fourier features (``scale`` 0.5 m, 6 octaves:
    periods 1 m down to 3 cm) -> Linear -> GELU(tanh) -> Linear, the last starting near zero so the
    tokenizer's tokens are what the policy first sees (Point-BERT's centre embedding, with octaves)."""

    d_model: int
    scale: float = 0.5
    num_frequencies: int = 6
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, positions: jax.Array) -> jax.Array:
        x = fourier_features(positions, self.scale, self.num_frequencies)
        x = FlatDense(self.d_model, dtype=self.dtype, kernel_init=_XAVIER, name="fc1")(x.astype(self.dtype))
        x = nn.gelu(x, approximate=True)
        return FlatDense(self.d_model, dtype=self.dtype, kernel_init=_EMBED_INIT, name="fc2")(x)


class TimestepEmbedder(nn.Module):
    """t: i32[B] -> one token f32[B, 1, d]: sinusoidal 256 -> Linear -> SiLU -> Linear."""

    d_model: int
    frequency_dim: int = 256
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, t: jax.Array) -> jax.Array:
        x = timestep_embedding(t, self.frequency_dim)
        x = FlatDense(self.d_model, dtype=self.dtype, kernel_init=_EMBED_INIT, name="fc1")(x)
        x = nn.silu(x)
        return FlatDense(self.d_model, dtype=self.dtype, kernel_init=_EMBED_INIT, name="fc2")(x)[:, None, :]


class FinalLayer(nn.Module):
    """hidden: f32[B, H, d] -> f32[B, H, D] (the prediction): RMSNorm(1e-6) -> Linear -> GELU(tanh) -> Linear.

    The last Linear starts at zero, so an untrained policy predicts 0 (DiT / official code).
    """

    d_model: int
    out_dim: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = RMSNorm(1e-6, name="norm")(x)
        x = FlatDense(self.d_model, dtype=self.dtype, kernel_init=_XAVIER, name="fc1")(x)
        x = nn.gelu(x, approximate=True)
        x = FlatDense(self.out_dim, dtype=self.dtype, kernel_init=nn.initializers.zeros, name="fc2")(x)
        return x.astype(jnp.float32)


# ----------------------------------------------------------------------------------- the policy

def _positions(mask: jax.Array, offset: jax.Array | int = 0) -> jax.Array:
    """mask: bool[B, T] -> i32[B, T]: number of real tokens before each slot, plus offset."""
    m = mask.astype(jnp.int32)
    return jnp.cumsum(m, axis=1) - m + jnp.reshape(jnp.asarray(offset, jnp.int32), (-1, 1))


def _masked(x: jax.Array, present: jax.Array) -> jax.Array:
    """Zeros x: [B, ...] where present: bool[B] is False (also clears NaN in absent inputs)."""
    return jnp.where(present.reshape(present.shape + (1,) * (x.ndim - 1)), x, jnp.zeros((), x.dtype))


def _image_tokenizer(cfg: MLAConfig, dt, pdt) -> nn.Module:
    return ImageTokenizer(cfg.d_model, cfg.patch_size, dtype=dt, param_dtype=pdt)


# modality (mla_jax.types.MODALITY_SPECS) -> (its submodule's name, a factory (config, dtype, param_dtype) -> tokenizer).
# A tokenizer maps the modality's field f32[B, *sample_shape] to tokens f32[B, T, d] (the point
# cloud's also returns its token centers f32[B, T, 3]).
_TOKENIZERS = {
    "point_cloud": ("point_tokenizer", lambda cfg, dt, pdt: PointCloudTokenizer(
        cfg.d_model, cfg.num_point_tokens, stages=cfg.point_stages, widths=cfg.point_widths, dtype=dt,
        param_dtype=pdt)),
    "image": ("image_tokenizer", _image_tokenizer),
    "wrist_image": ("wrist_image_tokenizer", _image_tokenizer),  # another camera: its own projection
    "tactile": ("tactile_tokenizer", lambda cfg, dt, pdt: TactileTokenizer(cfg.d_model, dtype=dt, param_dtype=pdt)),
    "state": ("state_tokenizer", lambda cfg, dt, pdt: StateTokenizer(cfg.d_model, dtype=dt, param_dtype=pdt)),
}


class MLAPolicy(nn.Module):
    """The policy network; see the module docstring for the sequence and its rules."""

    config: MLAConfig

    def setup(self):
        cfg = self.config
        d, dt, pdt = cfg.d_model, jnp.dtype(cfg.llama.dtype), jnp.dtype(cfg.llama.param_dtype)
        for modality in cfg.modalities:
            name, make = _TOKENIZERS[modality]
            setattr(self, name, make(cfg, dt, pdt))
        if cfg.point_position_embedding != "none" and "point_cloud" in cfg.modalities:
            self.point_position_embedder = PointPositionEmbedder(d, dtype=dt)
        self.backbone = Llama(cfg.llama)
        self.action_embedder = ActionEmbedder(d, dt)
        self.timestep_embedder = TimestepEmbedder(d, dtype=dt)
        self.final_layer = FinalLayer(d, cfg.action_dim, dt)

    # -- sequence pieces ---------------------------------------------------------------------

    def _embed_prefix(self, obs: Observation):
        """-> (embeddings [B, P, d], mask bool[B, P], point_centers f32[B, Tp, 3])."""
        cfg = self.config
        b = obs.image.shape[0]
        dt = jnp.dtype(cfg.llama.dtype)
        pieces, masks = [], []

        def add(tokens, mask):
            pieces.append(tokens.astype(dt))
            masks.append(mask)

        centers = jnp.zeros((b, 0, 3), jnp.float32)

        def add_modality(modality):
            nonlocal centers
            if modality not in cfg.modalities:
                return
            present = getattr(obs, MODALITY_FLAGS[modality])
            tokenizer = getattr(self, _TOKENIZERS[modality][0])
            tokens = tokenizer(_masked(getattr(obs, modality).astype(jnp.float32), present))
            if modality == "point_cloud":
                tokens, centers = tokens
                centers = _masked(centers.astype(jnp.float32), present)
                if cfg.point_position_embedding != "none":
                    # 'hand': where each part of the scene is relative to the fingertips, the
                    # offset a reaching action must close (arm 0's; zeros where not recorded)
                    hand = cfg.point_position_embedding == "hand"
                    origin = obs.fingertip_pos[:, :1].astype(jnp.float32) if hand else 0.0
                    tokens = tokens + self.point_position_embedder(centers - origin).astype(tokens.dtype)
            add(_masked(tokens, present), jnp.broadcast_to(present[:, None], tokens.shape[:2]))

        add(self.backbone.embed(jnp.full((b, 1), cfg.bos_id, jnp.int32)), jnp.ones((b, 1), bool))
        for modality in _BEFORE_TEXT:
            add_modality(modality)
        text_mask = obs.text_mask
        # Padded ids are replaced by BOS so that any value there (even out of the vocabulary) is inert.
        text = jnp.where(text_mask, obs.text_tokens.astype(jnp.int32), cfg.bos_id)
        add(jnp.where(text_mask[..., None], self.backbone.embed(text), 0), text_mask)
        for modality in _AFTER_TEXT:
            add_modality(modality)
        embeddings = jnp.concatenate(pieces, axis=1)
        mask = jnp.concatenate(masks, axis=1)
        if embeddings.shape[1] != cfg.prefix_len:
            raise ValueError(f"MLAPolicy: the tokenizers produced a prefix of {embeddings.shape[1]} tokens, the "
                             f"config's layout expects {cfg.prefix_len} ({token_layout(cfg)})")
        return embeddings, mask, centers

    def _embed_suffix(self, noisy_actions: jax.Array, timesteps: jax.Array) -> jax.Array:
        """-> [B, 1 + H, d]: the timestep token, then one token per noisy action step."""
        dt = jnp.dtype(self.config.llama.dtype)
        t_tok = self.timestep_embedder(timesteps).astype(dt)
        x_tok = self.action_embedder(noisy_actions.astype(jnp.float32)).astype(dt)
        return jnp.concatenate([t_tok, x_tok], axis=1)

    # -- entry points ------------------------------------------------------------------------

    def __call__(self, observation: Observation, noisy_actions: jax.Array, timesteps: jax.Array) -> PolicyOutput:
        """The full sequence in one pass. noisy_actions: f32[B, H, D]; timesteps: i32[B].

        Training uses :meth:`forward_shared` by default (``config.loss.shared_prefix``); this is the
        tiled form's pass and the reference it is tested against."""
        cfg = self.config
        validate_observation(observation, cfg)
        b = observation.image.shape[0]
        _validate_suffix(cfg, noisy_actions, timesteps, b)
        prefix, prefix_mask, centers = self._embed_prefix(observation)
        suffix = self._embed_suffix(noisy_actions, timesteps)
        embeddings = jnp.concatenate([prefix, suffix], axis=1)
        mask = jnp.concatenate([prefix_mask, jnp.ones(suffix.shape[:2], bool)], axis=1)
        out = self.backbone(embeddings, _positions(mask), mask)
        layout = token_layout(cfg)

        def block(name):
            start, stop = layout[name]
            return out.block_hidden[:, start:stop]

        a0, a1 = layout["actions"]
        return PolicyOutput(
            prediction=self.final_layer(out.last_hidden[:, a0:a1]),
            image_features=block("image"),
            point_features=block("point_cloud"),
            tactile_features=block("tactile"),
            point_centers=centers,
            last_hidden=out.last_hidden,
            token_mask=mask,
        )

    def forward_shared(self, observation: Observation, noisy_actions: jax.Array,
                       timesteps: jax.Array) -> PolicyOutput:
        """Training with r noisy suffixes per sample on ONE prefix pass.

        noisy_actions: f32[B, r, H, D]; timesteps: i32[B, r] (copy k of sample b at ``[b, k]``).
        Equal (up to float rounding) to ``__call__`` on the observation tiled r times, but the
        prefix (tokenizers and backbone, ~all of the sequence) runs once for B samples:

        1. the prefix goes through the backbone into a KV cache of exactly ``prefix_len`` slots;
        2. the r suffixes ``[t][x x H]`` of a sample are packed into one row of ``r * (1 + H)``
           tokens that reads that cache as a read-only context (``Llama(context=...)``), each
           suffix attending to the real prefix tokens and causally to its own tokens only
           (``segment_ids`` = copy index); every copy's RoPE positions start at the number of
           real prefix tokens, as in the full sequence. No k/v is copied r times; gradients reach
           the prefix through the cache's k/v.

        Returns a :class:`PolicyOutput` with ``prediction`` f32[B, r, H, D]; the block features and
        ``point_centers`` are the prefix pass's (B rows); ``last_hidden`` / ``token_mask`` are
        copy 0's full sequence (prefix pass + copy 0's suffix), [B, seq_len, ...] as ``__call__``.
        """
        cfg = self.config
        validate_observation(observation, cfg)
        b = observation.image.shape[0]
        _validate_shared_suffix(cfg, noisy_actions, timesteps, b)
        r, h, n, d = noisy_actions.shape[1], cfg.action_horizon, 1 + cfg.action_horizon, cfg.d_model
        prefix, prefix_mask, centers = self._embed_prefix(observation)
        cache = init_cache(cfg.llama, b, cfg.prefix_len, jnp.dtype(cfg.llama.dtype))
        pre = self.backbone(prefix, _positions(prefix_mask), prefix_mask, cache=cache, cache_index=0)

        suffix = self._embed_suffix(noisy_actions.reshape(b * r, h, cfg.action_dim), timesteps.reshape(b * r))
        suffix = suffix.reshape(b, r * n, d)  # copy-major within a row: copy k at [k * n, (k + 1) * n)
        start = jnp.sum(prefix_mask.astype(jnp.int32), axis=1)
        positions = start[:, None] + jnp.tile(jnp.arange(n, dtype=jnp.int32), r)[None]
        segments = jnp.broadcast_to(jnp.repeat(jnp.arange(r, dtype=jnp.int32), n)[None], (b, r * n))
        out = self.backbone(suffix, positions, jnp.ones((b, r * n), bool), context=pre.cache, segment_ids=segments)
        hidden = out.last_hidden.reshape(b, r, n, d)
        layout = token_layout(cfg)

        def block(name):
            start_, stop = layout[name]
            return pre.block_hidden[:, start_:stop]

        return PolicyOutput(
            prediction=self.final_layer(hidden[:, :, 1:]),
            image_features=block("image"),
            point_features=block("point_cloud"),
            tactile_features=block("tactile"),
            point_centers=centers,
            last_hidden=jnp.concatenate([pre.last_hidden, hidden[:, 0]], axis=1),
            token_mask=jnp.concatenate([prefix_mask, jnp.ones((b, n), bool)], axis=1),
        )

    def encode_prefix(self, observation: Observation) -> tuple[KVCache, int]:
        """Runs the prefix once. Returns (cache with room for the suffix, prefix_len P = the slot where
        the suffix goes). The number of real prefix tokens (the suffix's first RoPE position) is
        ``cache.mask[:, :P].sum(-1)``."""
        cfg = self.config
        validate_observation(observation, cfg)
        prefix, mask, _ = self._embed_prefix(observation)
        cache = init_cache(cfg.llama, prefix.shape[0], cfg.seq_len, jnp.dtype(cfg.llama.dtype))
        out = self.backbone(prefix, _positions(mask), mask, cache=cache, cache_index=0)
        return out.cache, cfg.prefix_len

    def denoise_suffix(self, cache: KVCache, noisy_actions: jax.Array, timesteps: jax.Array) -> jax.Array:
        """eps f32[B, H, D] for the suffix ``[t][x x H]`` on a prefix cache from :meth:`encode_prefix`."""
        cfg = self.config
        b = cache.mask.shape[0]
        _validate_suffix(cfg, noisy_actions, timesteps, b)
        suffix = self._embed_suffix(noisy_actions, timesteps)
        mask = jnp.ones(suffix.shape[:2], bool)
        start = jnp.sum(cache.mask[:, : cfg.prefix_len].astype(jnp.int32), axis=1)
        out = self.backbone(suffix, _positions(mask, start), mask, cache=cache, cache_index=cfg.prefix_len)
        return self.final_layer(out.last_hidden[:, 1:])


# ----------------------------------------------------------------------------------- sampling

def _initial_noise(config: MLAConfig, rng: jax.Array, batch: int, noise_scale):
    noise_rng, step_rng = diffusion.split_rng(rng, 2)
    x_T = diffusion.gaussian(noise_rng, (batch, config.action_horizon, config.action_dim), jnp.float32)
    return x_T * noise_scale, step_rng


def check_noise_scale(noise_scale) -> None:
    """Raises ValueError unless a concrete ``noise_scale`` (``sample_actions``) lies in [0, 1];
    a traced one is the caller's to check."""
    if not isinstance(noise_scale, jax.core.Tracer) and not 0.0 <= float(noise_scale) <= 1.0:
        raise ValueError(f"noise_scale must be in [0, 1] (1: the trained sampler), got {noise_scale!r}")


def _check_sampling_args(model: MLAPolicy, observation: Observation, num_steps: int, method: str,
                         noise_scale) -> None:
    if not isinstance(model, MLAPolicy):
        raise ValueError(f"model must be an MLAPolicy, got {type(model).__name__}")
    if method not in diffusion.SAMPLE_METHODS:
        raise ValueError(f"method must be one of {diffusion.SAMPLE_METHODS}, got {method!r}")
    if not isinstance(num_steps, int) or not 1 <= num_steps <= model.config.num_train_timesteps:
        raise ValueError(f"num_steps must be an int in [1, {model.config.num_train_timesteps}], got {num_steps!r}")
    check_noise_scale(noise_scale)
    validate_observation(observation, model.config)


@functools.partial(jax.jit, static_argnames=("model", "num_steps", "method"))
def _sample_cached(model, params, observation, rng, num_steps, method, noise_scale):
    cfg = model.config
    schedule = diffusion.make_schedule(cfg.num_train_timesteps, cfg.beta_schedule)
    cache, _ = model.apply(params, observation, method=MLAPolicy.encode_prefix)
    x_T, step_rng = _initial_noise(cfg, rng, observation.image.shape[0], noise_scale)

    def denoise(x, t):
        return model.apply(params, cache, x, t, method=MLAPolicy.denoise_suffix)

    return diffusion.sample(denoise, schedule, x_T, num_steps, method, step_rng, spacing=cfg.timestep_spacing,
                            prediction_type=cfg.prediction_type, clip_sample=cfg.clip_sample)


@functools.partial(jax.jit, static_argnames=("model", "num_steps", "method"))
def _sample_uncached(model, params, observation, rng, num_steps, method, noise_scale):
    cfg = model.config
    schedule = diffusion.make_schedule(cfg.num_train_timesteps, cfg.beta_schedule)
    x_T, step_rng = _initial_noise(cfg, rng, observation.image.shape[0], noise_scale)

    def denoise(x, t):
        return model.apply(params, observation, x, t).prediction

    return diffusion.sample(denoise, schedule, x_T, num_steps, method, step_rng, spacing=cfg.timestep_spacing,
                            prediction_type=cfg.prediction_type, clip_sample=cfg.clip_sample)


def sample_actions(model: MLAPolicy, params, observation: Observation, rng: jax.Array, num_steps: int = 4,
                   method: str = "ddim", noise_scale=1.0) -> jax.Array:
    """Normalized actions f32[B, H, D]: the prefix is encoded once into the KV cache, then each of the
    ``num_steps`` diffusion steps re-runs only ``[t][x x H]``. Initial noise comes from ``rng``: one
    key for the batch, or one per row (u32[B, 2]), which makes each row's actions independent of
    the rest of the batch (the evaluator splits environments over devices this way).

    ``noise_scale`` in [0, 1] multiplies the initial noise x_T (1: the trained sampler). A scripted
    expert's action is one function of the state, so the spread of the samples around it is the
    policy's error: a scale below 1 draws closer to the denoiser's mode, 0 makes DDIM
    deterministic (the chunk the denoiser maps the all-zero start to)."""
    _check_sampling_args(model, observation, num_steps, method, noise_scale)
    return _sample_cached(model, params, observation, rng, num_steps, method, noise_scale)


def sample_actions_uncached(model: MLAPolicy, params, observation: Observation, rng: jax.Array,
                            num_steps: int = 4, method: str = "ddim", noise_scale=1.0) -> jax.Array:
    """As :func:`sample_actions` but recomputing the full sequence every step (the reference)."""
    _check_sampling_args(model, observation, num_steps, method, noise_scale)
    return _sample_uncached(model, params, observation, rng, num_steps, method, noise_scale)


# ----------------------------------------------------------------------------------- init

def dummy_observation(config: MLAConfig, batch_size: int = 1) -> Observation:
    """An all-present observation of the config's shapes (zeros; text mask all True)."""
    return observation_of(config, batch_size, config.max_text_len, present=True)


def random_observation(config: MLAConfig, batch_size: int = 1, seed: int = 0) -> Observation:
    """An all-present observation of the config's shapes with random values (for benchmarks and tests):
    image in [0, 1], points in [-0.5, 0.5]^3, normal tactile, state in [-1, 1], non-special text ids."""
    rng = np.random.default_rng(seed)
    obs = observation_of(config, batch_size, config.max_text_len, present=True, rng=rng)
    return obs.replace(
        text_tokens=jnp.asarray(rng.integers(3, config.llama.vocab_size, obs.text_tokens.shape), jnp.int32))


def init_policy(config: MLAConfig, rng: jax.Array, batch_size: int = 1, *, boxed: bool = False) -> dict:
    """Variables ``{'params': ...}`` of :class:`MLAPolicy` from dummy inputs of the config's shapes.

    With ``boxed`` the backbone's leaves keep their ``nn.LogicallyPartitioned`` axis names (for
    ``mla_jax.model.sharding``); otherwise they are plain arrays. Works under ``jax.eval_shape``.
    """
    model = MLAPolicy(config)
    obs = dummy_observation(config, batch_size)
    actions = jnp.zeros((batch_size, config.action_horizon, config.action_dim), jnp.float32)
    t = jnp.zeros((batch_size,), jnp.int32)
    variables = jax.jit(model.init)(rng, obs, actions, t)
    return variables if boxed else nn.meta.unbox(variables)
