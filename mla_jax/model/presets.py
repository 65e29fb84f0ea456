"""LLaMA backbone configuration and the named model sizes.

Three presets share one config type:

* ``tiny``  - unit tests; compiles in seconds.
* ``small`` - CPU experiments on the rig's tasks.
* ``rig``   - half the small preset's width, 4 blocks: rig policies trained on 2 CPU cores.
* ``7b``    - the paper's LLaMA-2-7B shape. Its vocabulary is 32064: LLaMA-2's 32000 SentencePiece
  ids plus the specials of the official code (``<PAD>``, ``<BOD>``, ``<EOD>`` at 32000-32002), padded
  to a multiple of 64 as the official code pads its embedding table. It keeps the LM head, as the
  official code's ``LlamaForCausalLM`` does, so that it counts LLaMA-2-7B's 6.74 B parameters
  (6.61 B without the head: ``preset("7b", lm_head=False)``). Its blocks are scanned
  (``scan_layers``): a sharded forward then compiles ~8x faster with ~30x less scratch memory
  than with 32 unrolled blocks.

``from_hf_config`` reads a Hugging Face ``config.json`` dict (transformers v4 or v5 layout).
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Optional

from mla_jax.errors import UnknownNameError

_DTYPES = ("float32", "bfloat16")


@dataclasses.dataclass(frozen=True)
class LlamaConfig:
    """Shape and numerics of the LLaMA backbone.

    ``feature_block`` is the 1-based index of the block whose output the contrastive loss reads
    (Hugging Face ``hidden_states[feature_block]``). ``dtype`` is the compute dtype; parameters are
    stored in ``param_dtype``. ``remat`` recomputes each block's activations in the backward pass.
    ``lm_head`` adds the untied output projection (``Llama.logits``); the action policy does not
    need it, but a full LLaMA checkpoint carries it. ``scan_layers`` runs the blocks as two
    ``nn.scan``s (blocks 1..feature_block, then the rest) with stacked params, which compiles in
    time independent of depth; ``llama.stack_layers`` converts per-block params to that layout.
    """

    vocab_size: int
    d_model: int
    num_layers: int
    num_heads: int
    num_kv_heads: int
    mlp_dim: int
    max_seq_len: int
    head_dim: Optional[int] = None
    rms_eps: float = 1e-5
    rope_theta: float = 1e4
    feature_block: int = 8
    dtype: str = "float32"
    param_dtype: str = "float32"
    remat: bool = False
    lm_head: bool = False
    scan_layers: bool = False

    def __post_init__(self):
        for name in ("vocab_size", "d_model", "num_layers", "num_heads", "num_kv_heads", "mlp_dim",
                     "max_seq_len"):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0:
                raise ValueError(f"LlamaConfig.{name} must be a positive int, got {value!r}")
        if self.head_dim is None:
            if self.d_model % self.num_heads:
                raise ValueError(
                    f"LlamaConfig: d_model={self.d_model} is not divisible by num_heads={self.num_heads}; "
                    "give head_dim explicitly")
            object.__setattr__(self, "head_dim", self.d_model // self.num_heads)
        if self.head_dim % 2:
            raise ValueError(f"LlamaConfig.head_dim must be even for RoPE, got {self.head_dim}")
        if self.num_heads % self.num_kv_heads:
            raise ValueError(
                f"LlamaConfig: num_heads={self.num_heads} must be a multiple of num_kv_heads={self.num_kv_heads}")
        if not 1 <= self.feature_block <= self.num_layers:
            raise ValueError(
                f"LlamaConfig.feature_block={self.feature_block} must be in [1, num_layers={self.num_layers}]")
        for name in ("dtype", "param_dtype"):
            if getattr(self, name) not in _DTYPES:
                raise ValueError(f"LlamaConfig.{name} must be one of {_DTYPES}, got {getattr(self, name)!r}")

    @property
    def num_query_groups(self) -> int:
        """Query heads per key/value head (GQA group size)."""
        return self.num_heads // self.num_kv_heads

    def replace(self, **changes: Any) -> "LlamaConfig":
        """A copy with ``changes`` applied.

        A head_dim that was derived (d_model // num_heads) is derived again when d_model or
        num_heads change; an explicit one that differs from it is kept.
        """
        derived = self.head_dim == self.d_model // self.num_heads
        if "head_dim" not in changes and derived and ({"d_model", "num_heads"} & set(changes)):
            changes["head_dim"] = None
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "LlamaConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"LlamaConfig.from_dict: unknown keys {unknown}")
        return cls(**values)


_PRESETS = {
    "tiny": dict(vocab_size=512, d_model=64, num_layers=2, num_heads=4, num_kv_heads=2, mlp_dim=128,
                 feature_block=1, max_seq_len=1024),
    "small": dict(vocab_size=512, d_model=256, num_layers=6, num_heads=8, num_kv_heads=4, mlp_dim=688,
                  feature_block=2, max_seq_len=1024),
    # Sized for training rig policies on a 2-core CPU in an hour or two.
    "rig": dict(vocab_size=512, d_model=128, num_layers=4, num_heads=4, num_kv_heads=2, mlp_dim=344,
                feature_block=2, max_seq_len=512),
    "7b": dict(vocab_size=32064, d_model=4096, num_layers=32, num_heads=32, num_kv_heads=32, mlp_dim=11008,
               rms_eps=1e-5, rope_theta=1e4, feature_block=8, max_seq_len=2048, lm_head=True,
               scan_layers=True),
}

PRESET_NAMES = tuple(_PRESETS)


def preset(name: str, **overrides: Any) -> LlamaConfig:
    """The named config (``tiny``, ``small``, ``7b``), optionally with fields overridden."""
    if name not in _PRESETS:
        raise UnknownNameError(f"unknown LLaMA preset {name!r}; choose one of {PRESET_NAMES}")
    return LlamaConfig(**{**_PRESETS[name], **overrides})


def _rope_theta(hf: Mapping[str, Any]) -> float:
    # transformers v5 moved rope_theta into rope_parameters; v4 keeps it top-level with rope_scaling.
    params = hf.get("rope_parameters") or {}
    scaling = hf.get("rope_scaling") or {}
    for source in (params, scaling):
        rope_type = source.get("rope_type", source.get("type", "default"))
        if rope_type != "default":
            raise ValueError(
                f"Hugging Face config: rope_type {rope_type!r} is not supported (only plain RoPE, 'default')")
    return float(params.get("rope_theta", hf.get("rope_theta", 1e4)))


def from_hf_config(hf: Mapping[str, Any], *, feature_block: int = 8, max_seq_len: Optional[int] = None,
                   dtype: str = "float32", param_dtype: str = "float32", lm_head: bool = False) -> LlamaConfig:
    """A ``LlamaConfig`` from a Hugging Face LLaMA ``config.json`` dict.

    ``feature_block`` is clamped to the model's depth. Architectures our backbone does not
    implement (biases, other activations, scaled RoPE) raise instead of loading silently wrong.
    """
    required = ("vocab_size", "hidden_size", "num_hidden_layers", "num_attention_heads", "intermediate_size")
    missing = [k for k in required if k not in hf]
    if missing:
        raise ValueError(f"Hugging Face config is missing keys {missing}")
    model_type = hf.get("model_type", "llama")
    if model_type != "llama":
        raise ValueError(f"Hugging Face config: model_type {model_type!r} is not 'llama'")
    act = hf.get("hidden_act", "silu")
    if act != "silu":
        raise ValueError(f"Hugging Face config: hidden_act {act!r} is not supported (SwiGLU uses 'silu')")
    for key in ("attention_bias", "mlp_bias"):
        if hf.get(key, False):
            raise ValueError(f"Hugging Face config: {key}=True is not supported (our projections have no bias)")
    num_layers = int(hf["num_hidden_layers"])
    num_heads = int(hf["num_attention_heads"])
    return LlamaConfig(
        vocab_size=int(hf["vocab_size"]),
        d_model=int(hf["hidden_size"]),
        num_layers=num_layers,
        num_heads=num_heads,
        num_kv_heads=int(hf.get("num_key_value_heads") or num_heads),
        head_dim=hf.get("head_dim"),
        mlp_dim=int(hf["intermediate_size"]),
        rms_eps=float(hf.get("rms_norm_eps", 1e-6)),
        rope_theta=_rope_theta(hf),
        max_seq_len=int(max_seq_len or hf.get("max_position_embeddings", 2048)),
        feature_block=max(1, min(feature_block, num_layers)),
        dtype=dtype,
        param_dtype=param_dtype,
        lm_head=lm_head,
    )
