"""The LLaMA decoder backbone (Flax linen), numerically matching Hugging Face ``LlamaModel``.

RMSNorm, half-split ("rotate_half") RoPE, grouped-query attention, SwiGLU MLP, a causal plus
padding mask and a static-shape KV cache. Parameter names follow Hugging Face's module names
(``embed_tokens``, ``layers_{i}/self_attn/q_proj``, ...) so that a checkpoint maps onto our tree
with transposes only (see ``mla_jax.model.hf_import``). With ``config.scan_layers`` the blocks
are two ``nn.scan``s, ``layer_scan_0`` (blocks 1..feature_block) and ``layer_scan_1`` (the rest),
whose params carry a leading layer axis (logical name ``layers``); ``stack_layers`` /
``unstack_layers`` convert between the two layouts.

Initialising: ``Llama(cfg).init(rng, embeddings, positions, attention_mask)`` creates every
parameter, the token embedding table included (the ``__call__`` path touches it while
initialising), or use ``init_params(cfg, rng)``. Parameters come back wrapped in
``nn.LogicallyPartitioned`` boxes carrying logical axis names; ``flax.linen.meta.unbox`` strips
them, and ``mla_jax.model.sharding.param_shardings`` turns them into ``NamedSharding``s.

Calling::

    tokens_emb = model.apply(variables, tokens, method=Llama.embed)        # f32[B, T, d]
    out = model.apply(variables, embeddings, positions, attention_mask)    # LlamaOutput

KV cache: ``cache = init_cache(cfg, B, max_len)``; ``model.apply(..., cache=cache, cache_index=i)``
writes the new keys/values at ``[i, i + T)`` and attends over every slot ``< i + T`` (causally
among the new tokens) whose recorded key mask is True. The returned cache holds the write; a
caller that re-runs a suffix on a fixed prefix simply keeps passing the prefix cache.

Read-only context: ``model.apply(..., context=cache, segment_ids=seg)`` runs T new tokens that
attend to every slot of ``cache`` whose mask is True and, causally, to the new tokens of the same
segment (``seg``: i32[B, T]; None = one segment). Nothing is written and no cache comes back, so
the context needs no spare slots and the new tokens' keys are never copied into it. Training
uses it to run r packed noisy suffixes of one sample (one segment each) on a single prefix pass;
gradients flow into the context's k/v.
"""
from __future__ import annotations

import functools
from typing import Optional, Union

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from mla_jax.layers import FlatDense
from mla_jax.model.presets import LlamaConfig

# Logical axis names of activations and of the KV cache (mapped onto the mesh by sharding.py).
ACT_EMBED = ("batch", "length", "embed")
ACT_HEADS = ("batch", "length", "heads", "head_dim")
ACT_KV_HEADS = ("batch", "length", "kv_heads", "head_dim")
ACT_MLP = ("batch", "length", "mlp")
CACHE_KV_AXES = ("layers", "batch", "cache_length", "kv_heads", "head_dim")
CACHE_MASK_AXES = ("batch", "cache_length")

_DENSE_INIT = nn.initializers.normal(stddev=0.02)
_MASK_VALUE = -0.7 * float(np.finfo(np.float32).max)


@flax.struct.dataclass
class KVCache:
    """Static-shape key/value cache for all layers.

    k, v: [L, B, max_len, num_kv_heads, head_dim] (post-RoPE keys), mask: bool[B, max_len]
    (True = the slot holds a real token that later queries may attend to).
    """

    k: jax.Array
    v: jax.Array
    mask: jax.Array

    @property
    def max_len(self) -> int:
        return self.k.shape[2]


@flax.struct.dataclass
class LlamaOutput:
    """last_hidden: f32[B, T, d] after the final RMSNorm (HF ``last_hidden_state``);
    block_hidden: f32[B, T, d] output of block ``feature_block`` before any norm
    (HF ``hidden_states[feature_block]``); cache: the updated KVCache or None."""

    last_hidden: jax.Array
    block_hidden: jax.Array
    cache: Optional[KVCache] = None


def init_cache(config: LlamaConfig, batch_size: int, max_len: int, dtype=jnp.float32) -> KVCache:
    """An empty cache (all slots masked out) for ``batch_size`` sequences of up to ``max_len`` tokens."""
    if max_len > config.max_seq_len:
        raise ValueError(f"init_cache: max_len={max_len} exceeds config.max_seq_len={config.max_seq_len}")
    shape = (config.num_layers, batch_size, max_len, config.num_kv_heads, config.head_dim)
    return KVCache(k=jnp.zeros(shape, dtype), v=jnp.zeros(shape, dtype),
                   mask=jnp.zeros((batch_size, max_len), bool))


def rotate_half(x: jax.Array) -> jax.Array:
    """[..., hd] -> [-x[..., hd/2:], x[..., :hd/2]] (Hugging Face / GPT-NeoX RoPE layout)."""
    half = x.shape[-1] // 2
    return jnp.concatenate([-x[..., half:], x[..., :half]], axis=-1)


def rope_cos_sin(positions: jax.Array, head_dim: int, theta: float):
    """positions: i32[B, T] -> (cos, sin): f32[B, T, head_dim], frequencies repeated over both halves."""
    inv_freq = 1.0 / (theta ** (np.arange(0, head_dim, 2, dtype=np.float32) / head_dim))
    freqs = positions.astype(jnp.float32)[..., None] * jnp.asarray(inv_freq, jnp.float32)
    emb = jnp.concatenate([freqs, freqs], axis=-1)
    return jnp.cos(emb), jnp.sin(emb)


def apply_rope(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """x: [B, T, heads, hd]; cos, sin: f32[B, T, hd]. Rotation in x's dtype, as Hugging Face does."""
    cos = cos[:, :, None, :].astype(x.dtype)
    sin = sin[:, :, None, :].astype(x.dtype)
    return x * cos + rotate_half(x) * sin


class RMSNorm(nn.Module):
    """x * rsqrt(mean(x^2) + eps) in float32, cast back, then scaled (HF's order of operations)."""

    eps: float
    param_dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        weight = self.param("weight", nn.with_logical_partitioning(nn.initializers.ones, ("embed",)),
                            (x.shape[-1],), self.param_dtype)
        x32 = x.astype(jnp.float32)
        y = x32 * jax.lax.rsqrt(jnp.mean(x32 * x32, axis=-1, keepdims=True) + self.eps)
        return weight.astype(x.dtype) * y.astype(x.dtype)


def _dense(features: int, axes, name: str, cfg: LlamaConfig) -> FlatDense:
    return FlatDense(features, use_bias=False, dtype=jnp.dtype(cfg.dtype), param_dtype=jnp.dtype(cfg.param_dtype),
                     kernel_init=nn.with_logical_partitioning(_DENSE_INIT, axes), name=name)


class Attention(nn.Module):
    """Grouped-query causal self-attention with RoPE and an optional per-layer cache slice."""

    config: LlamaConfig

    @nn.compact
    def __call__(self, x, cos, sin, attention_mask, cache_kv=None, cache_mask=None, cache_index=None,
                 segment_ids=None):
        """x: [B, T, d]; cos/sin: f32[B, T, hd]; attention_mask: bool[B, T].

        cache_kv: optional (k, v) of [B, M, kv_heads, hd] and cache_mask bool[B, M]; then returns
        (out, (k', v')) with the new keys/values written at [cache_index, cache_index + T).
        With cache_kv but ``cache_index=None`` the cache is a read-only context: the new tokens
        attend to its unmasked slots and to themselves (keys [M + T]); returns (out, None).
        segment_ids: optional i32[B, T]; new tokens attend only to new tokens of their own segment.
        """
        cfg = self.config
        b, t, _ = x.shape
        h, kvh, hd, g = cfg.num_heads, cfg.num_kv_heads, cfg.head_dim, cfg.num_query_groups
        q = _dense(h * hd, ("embed", "heads"), "q_proj", cfg)(x).reshape(b, t, h, hd)
        k = _dense(kvh * hd, ("embed", "kv_heads"), "k_proj", cfg)(x).reshape(b, t, kvh, hd)
        v = _dense(kvh * hd, ("embed", "kv_heads"), "v_proj", cfg)(x).reshape(b, t, kvh, hd)
        q = nn.with_logical_constraint(apply_rope(q, cos, sin), ACT_HEADS)
        k = nn.with_logical_constraint(apply_rope(k, cos, sin), ACT_KV_HEADS)
        v = nn.with_logical_constraint(v, ACT_KV_HEADS)

        query_idx = jnp.arange(t)
        context_mask = None
        if cache_kv is None:
            keys, values, key_mask = k, v, attention_mask
            key_idx = jnp.arange(t)
            new_cache = None
        elif cache_index is None:  # read-only context: keys = [context slots, new tokens]
            ck, cv = cache_kv
            keys = jnp.concatenate([ck.astype(q.dtype), k], axis=1)
            values = jnp.concatenate([cv.astype(q.dtype), v], axis=1)
            key_mask, key_idx = attention_mask, jnp.arange(t)
            context_mask = cache_mask
            new_cache = None
        else:
            ck, cv = cache_kv
            keys = jax.lax.dynamic_update_slice(ck, k.astype(ck.dtype), (0, cache_index, 0, 0))
            values = jax.lax.dynamic_update_slice(cv, v.astype(cv.dtype), (0, cache_index, 0, 0))
            key_mask = cache_mask
            key_idx = jnp.arange(ck.shape[1])
            query_idx = query_idx + cache_index
            new_cache = (keys, values)
            keys, values = keys.astype(q.dtype), values.astype(q.dtype)

        # mask: bool[B, 1, 1, T, S]; causal by sequence slot, so left padding keeps positions free.
        causal = key_idx[None, :] <= query_idx[:, None]
        mask = causal[None] & key_mask[:, None, :]
        if segment_ids is not None:
            mask = mask & (segment_ids[:, :, None] == segment_ids[:, None, :])
        if context_mask is not None:
            mask = jnp.concatenate([jnp.broadcast_to(context_mask[:, None, :], (b, t, context_mask.shape[1])),
                                    mask], axis=-1)
        mask = mask[:, None, None]

        # q head j*g + i uses kv head j (HF repeat_kv): group query heads as [kv_heads, g].
        # Batch dims lead explicitly: the whole forward ran 1.4-1.8x faster on XLA:CPU than with
        # the head axes left in the middle of the einsums.
        q = q.reshape(b, t, kvh, g, hd).transpose(0, 2, 3, 1, 4)  # [B, K, G, T, hd]
        keys, values = keys.transpose(0, 2, 1, 3), values.transpose(0, 2, 1, 3)  # [B, K, S, hd]
        scores = jnp.einsum("bkgtd,bksd->bkgts", q, keys, preferred_element_type=jnp.float32)
        scores = scores.astype(jnp.float32) * (hd ** -0.5)
        scores = jnp.where(mask, scores, _MASK_VALUE)
        probs = jax.nn.softmax(scores, axis=-1).astype(values.dtype)
        out = jnp.einsum("bkgts,bksd->bkgtd", probs, values)
        out = out.transpose(0, 3, 1, 2, 4).reshape(b, t, h * hd)
        out = _dense(cfg.d_model, ("heads", "embed"), "o_proj", cfg)(out)
        return out, new_cache


class MLP(nn.Module):
    """SwiGLU: down(silu(gate(x)) * up(x))."""

    config: LlamaConfig

    @nn.compact
    def __call__(self, x):
        cfg = self.config
        gate = _dense(cfg.mlp_dim, ("embed", "mlp"), "gate_proj", cfg)(x)
        up = _dense(cfg.mlp_dim, ("embed", "mlp"), "up_proj", cfg)(x)
        hidden = nn.with_logical_constraint(nn.silu(gate) * up, ACT_MLP)
        return _dense(cfg.d_model, ("mlp", "embed"), "down_proj", cfg)(hidden)


class DecoderBlock(nn.Module):
    """x + attn(norm(x)), then + mlp(norm(x)) (pre-norm LLaMA block)."""

    config: LlamaConfig

    @nn.compact
    def __call__(self, x, cos, sin, attention_mask, cache_kv=None, cache_mask=None, cache_index=None,
                 segment_ids=None):
        cfg = self.config
        pdt = jnp.dtype(cfg.param_dtype)
        attn_out, new_kv = Attention(cfg, name="self_attn")(
            RMSNorm(cfg.rms_eps, pdt, name="input_layernorm")(x), cos, sin, attention_mask,
            cache_kv, cache_mask, cache_index, segment_ids)
        x = nn.with_logical_constraint(x + attn_out, ACT_EMBED)
        x = x + MLP(cfg, name="mlp")(RMSNorm(cfg.rms_eps, pdt, name="post_attention_layernorm")(x))
        return nn.with_logical_constraint(x, ACT_EMBED), new_kv


def _check_context(cfg: LlamaConfig, bt, context, segment_ids):
    if context is not None:
        m = context.max_len
        want = (cfg.num_layers, bt[0], m, cfg.num_kv_heads, cfg.head_dim)
        if context.k.shape != want or context.v.shape != want or context.mask.shape != (bt[0], m):
            raise ValueError(f"Llama: context k/v must be [L, B, M, kv_heads, hd] = {want} with mask [B, M], got "
                             f"k {context.k.shape}, v {context.v.shape}, mask {context.mask.shape}")
    if segment_ids is not None:
        if tuple(segment_ids.shape) != tuple(bt) or not jnp.issubdtype(segment_ids.dtype, jnp.integer):
            raise ValueError(f"Llama: segment_ids must be integer [B, T] = {bt}, got "
                             f"{segment_ids.dtype}{list(segment_ids.shape)}")


def _check_inputs(cfg: LlamaConfig, embeddings, positions, attention_mask, cache, cache_index):
    if embeddings.ndim != 3 or embeddings.shape[-1] != cfg.d_model:
        raise ValueError(f"Llama: embeddings must be [B, T, {cfg.d_model}], got shape {embeddings.shape}")
    bt = embeddings.shape[:2]
    if positions.shape != bt:
        raise ValueError(f"Llama: positions must be [B, T] = {bt}, got shape {positions.shape}")
    if not jnp.issubdtype(positions.dtype, jnp.integer):
        raise ValueError(f"Llama: positions must be an integer array, got dtype {positions.dtype}")
    if attention_mask.shape != bt:
        raise ValueError(f"Llama: attention_mask must be [B, T] = {bt}, got shape {attention_mask.shape}")
    if attention_mask.dtype != jnp.bool_:
        raise ValueError(f"Llama: attention_mask must be bool (True = real token), got dtype {attention_mask.dtype}")
    if cache is not None:
        want = (cfg.num_layers, bt[0], cache.max_len, cfg.num_kv_heads, cfg.head_dim)
        if cache.k.shape != want or cache.v.shape != want or cache.mask.shape != (bt[0], cache.max_len):
            raise ValueError(f"Llama: cache k/v must be {want} and mask {(bt[0], cache.max_len)}, got "
                             f"k {cache.k.shape}, v {cache.v.shape}, mask {cache.mask.shape}")
        if isinstance(cache_index, int) and not 0 <= cache_index <= cache.max_len - bt[1]:
            raise ValueError(f"Llama: cache_index={cache_index} + T={bt[1]} exceeds cache max_len={cache.max_len}")
    elif bt[1] > cfg.max_seq_len:
        raise ValueError(f"Llama: sequence length {bt[1]} exceeds config.max_seq_len={cfg.max_seq_len}")


class Llama(nn.Module):
    """The decoder stack: ``embed`` maps tokens to embeddings, ``__call__`` runs the blocks."""

    config: LlamaConfig

    def setup(self):
        cfg = self.config
        self.embed_tokens = nn.Embed(
            cfg.vocab_size, cfg.d_model, dtype=jnp.dtype(cfg.dtype), param_dtype=jnp.dtype(cfg.param_dtype),
            embedding_init=nn.with_logical_partitioning(_DENSE_INIT, ("vocab", "embed")))
        if cfg.scan_layers:
            # Two scans so that the feature block's output is a carry between them, not a stacked
            # [L, B, T, d] output of every block.
            self.layer_scans = [_scanned_blocks(cfg, n, name) for name, n in scan_groups(cfg)]
        else:
            block = nn.remat(DecoderBlock) if cfg.remat else DecoderBlock
            self.layers = [block(cfg, name=f"layers_{i}") for i in range(cfg.num_layers)]
        self.norm = RMSNorm(cfg.rms_eps, jnp.dtype(cfg.param_dtype))
        if cfg.lm_head:
            self.lm_head = _dense(cfg.vocab_size, ("embed", "vocab"), "lm_head", cfg)

    def logits(self, last_hidden: jax.Array) -> jax.Array:
        """last_hidden: [B, T, d] (after the final norm) -> f32[B, T, vocab] (needs config.lm_head)."""
        if not self.config.lm_head:
            raise ValueError("Llama.logits: this config has lm_head=False")
        return self.lm_head(last_hidden).astype(jnp.float32)

    def embed(self, tokens: jax.Array) -> jax.Array:
        """tokens: i32[B, T] -> [B, T, d] in the compute dtype."""
        if not jnp.issubdtype(tokens.dtype, jnp.integer):
            raise ValueError(f"Llama.embed: tokens must be integer ids, got dtype {tokens.dtype}")
        return nn.with_logical_constraint(self.embed_tokens(tokens), ACT_EMBED)

    def __call__(self, embeddings: jax.Array, positions: jax.Array, attention_mask: jax.Array,
                 cache: Optional[KVCache] = None,
                 cache_index: Union[int, jax.Array, None] = None, *,
                 context: Optional[KVCache] = None,
                 segment_ids: Optional[jax.Array] = None) -> LlamaOutput:
        """embeddings: [B, T, d]; positions: i32[B, T] (RoPE positions); attention_mask: bool[B, T].

        With ``cache``, the tokens occupy cache slots [cache_index, cache_index + T) (default 0).
        A Python-int index is range-checked; a traced one cannot be, and XLA clamps an
        out-of-range write, so keep cache_index + T <= cache.max_len.

        With ``context`` (a KVCache of any length M, read only; exclusive with ``cache``) the tokens
        attend to its unmasked slots and causally to each other; ``segment_ids`` (i32[B, T])
        further restricts the new tokens to their own segment. The output has no cache.
        """
        cfg = self.config
        if context is not None and cache is not None:
            raise ValueError("Llama: pass either cache (written) or context (read only), not both")
        _check_inputs(cfg, embeddings, positions, attention_mask, cache, cache_index)
        _check_context(cfg, embeddings.shape[:2], context, segment_ids)
        if self.is_initializing():
            # init through __call__ must also create the embedding table.
            self.embed_tokens(jnp.zeros((1, 1), jnp.int32))
            if cfg.lm_head:
                self.lm_head(jnp.zeros((1, 1, cfg.d_model), jnp.dtype(cfg.dtype)))
        x = nn.with_logical_constraint(embeddings.astype(jnp.dtype(cfg.dtype)), ACT_EMBED)
        cos, sin = rope_cos_sin(positions, cfg.head_dim, cfg.rope_theta)

        cache_mask = None
        if cache is not None:
            cache_index = 0 if cache_index is None else cache_index
            cache_mask = jax.lax.dynamic_update_slice(cache.mask, attention_mask, (0, cache_index))
        elif context is not None:
            # The blocks read a read-only context as a cache with no index (see Attention).
            cache, cache_mask, cache_index = context, context.mask, None
        if cfg.scan_layers:
            x, block_hidden, new_cache = self._run_scans(x, cos, sin, attention_mask, cache, cache_mask, cache_index,
                                                         segment_ids)
            return LlamaOutput(last_hidden=self.norm(x), block_hidden=block_hidden, cache=new_cache)
        new_k, new_v = [], []
        block_hidden = None
        for i, layer in enumerate(self.layers):
            layer_kv = None if cache is None else (cache.k[i], cache.v[i])
            x, kv = layer(x, cos, sin, attention_mask, layer_kv, cache_mask, cache_index, segment_ids)
            if kv is not None:
                new_k.append(kv[0])
                new_v.append(kv[1])
            if i + 1 == cfg.feature_block:
                block_hidden = x
        new_cache = None
        if new_k:
            new_cache = KVCache(k=jnp.stack(new_k), v=jnp.stack(new_v), mask=cache_mask)
        return LlamaOutput(last_hidden=self.norm(x), block_hidden=block_hidden, cache=new_cache)

    def _run_scans(self, x, cos, sin, attention_mask, cache, cache_mask, cache_index, segment_ids=None):
        new_k, new_v = [], []
        block_hidden = None
        start = 0
        for (_, n), scan in zip(scan_groups(self.config), self.layer_scans):
            layer_kv = None if cache is None else (cache.k[start:start + n], cache.v[start:start + n])
            x, kv = scan(x, cos, sin, attention_mask, layer_kv, cache_mask, cache_index, segment_ids)
            if kv is not None:
                new_k.append(kv[0])
                new_v.append(kv[1])
            start += n
            if block_hidden is None:
                block_hidden = x
        new_cache = None
        if new_k:
            new_cache = KVCache(k=jnp.concatenate(new_k), v=jnp.concatenate(new_v), mask=cache_mask)
        return x, block_hidden, new_cache


def scan_groups(config: LlamaConfig):
    """(module name, number of blocks) of the scanned layout: blocks 1..feature_block, then the rest."""
    groups = [("layer_scan_0", config.feature_block)]
    if config.num_layers > config.feature_block:
        groups.append(("layer_scan_1", config.num_layers - config.feature_block))
    return groups


def _scanned_blocks(cfg: LlamaConfig, length: int, name: str):
    block = nn.remat(DecoderBlock) if cfg.remat else DecoderBlock
    # Carry x; scan the per-layer cache slices (axis 0); broadcast RoPE, masks, the index and segments.
    return nn.scan(block, variable_axes={"params": 0}, split_rngs={"params": True},
                   in_axes=(nn.broadcast, nn.broadcast, nn.broadcast, 0, nn.broadcast, nn.broadcast, nn.broadcast),
                   length=length, metadata_params={nn.PARTITION_NAME: "layers"})(cfg, name=name)


def stack_layers(params: dict, config: LlamaConfig) -> dict:
    """Per-block params (``layers_{i}``) -> the scanned layout (``layer_scan_{0,1}``, leading layer axis)."""
    out = {k: v for k, v in params.items() if not k.startswith("layers_")}
    missing = [f"layers_{i}" for i in range(config.num_layers) if f"layers_{i}" not in params]
    if missing:
        raise ValueError(f"stack_layers: params lack {missing}")
    start = 0
    for name, n in scan_groups(config):
        blocks = [params[f"layers_{i}"] for i in range(start, start + n)]
        out[name] = jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *blocks)
        start += n
    return out


def unstack_layers(params: dict, config: LlamaConfig) -> dict:
    """The scanned layout -> per-block params ``layers_{i}`` (the inverse of ``stack_layers``)."""
    out = {k: v for k, v in params.items() if not k.startswith("layer_scan_")}
    start = 0
    for name, n in scan_groups(config):
        if name not in params:
            raise ValueError(f"unstack_layers: params lack {name!r}")
        for j in range(n):
            out[f"layers_{start + j}"] = jax.tree_util.tree_map(lambda x: x[j], params[name])
        start += n
    return out


def dummy_inputs(batch_size: int = 1, length: int = 8, d_model: int = 8):
    """(embeddings, positions, attention_mask) of the given shapes, for ``init`` and ``eval_shape``."""
    return (jnp.zeros((batch_size, length, d_model), jnp.float32),
            jnp.broadcast_to(jnp.arange(length, dtype=jnp.int32), (batch_size, length)),
            jnp.ones((batch_size, length), bool))


def init_params(config: LlamaConfig, rng: jax.Array) -> dict:
    """All backbone variables ({'params': ...}, logically boxed) from a short dummy sequence."""
    return Llama(config).init(rng, *dummy_inputs(1, 8, config.d_model))


def abstract_params(config: LlamaConfig) -> dict:
    """``init_params`` as ShapeDtypeStructs (logically boxed), without allocating anything."""
    return jax.eval_shape(functools.partial(init_params, config), jax.random.key(0))


@functools.lru_cache(maxsize=None)
def num_params(config: LlamaConfig) -> int:
    """Parameter count of the backbone, computed abstractly (no allocation)."""
    shapes = abstract_params(config)
    return int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(nn.meta.unbox(shapes))))
