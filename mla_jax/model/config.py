"""The MLA policy's configuration: backbone, tokenizer shapes, action head, diffusion.

Three presets mirror the backbone's (``mla_jax.model.presets``):

* ``tiny``  - LLaMA tiny; 28 px image, 14 px patches -> 4 image tokens; 64 points -> 8 point tokens;
  24 text tokens. For unit tests.
* ``small`` - LLaMA small; 64 px image, 8 px patches -> 64 tokens; 512 points -> 64 tokens; 80 text.
* ``rig``   - LLaMA rig (d 128, 4 blocks); 64 px image, 16 px patches -> 16 tokens; 256 points -> 32
  tokens; 16 text slots (the bare prompt, one token per word). Rig policies on a 2-core CPU.
* ``7b``    - LLaMA-2-7B; 224 px, 14 px patches -> 256 tokens; 1024 points -> 256 tokens; 64 text.

The point tokenizer has three FPS + kNN blocks (the paper, after Lift3D); ``point_stages`` lists
each block's ``(num_centers, k)`` (its last ``num_centers`` is the number of point tokens) and
``point_widths`` each block's feature width.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Optional

from mla_jax.errors import UnknownNameError
from mla_jax.model.diffusion import PREDICTION_TYPES, TIMESTEP_SPACINGS
from mla_jax.model.presets import LlamaConfig, preset
from mla_jax.types import ACTION_DIM_PER_ARM, MODALITY, MODALITY_SPECS, STATE_DIM_PER_ARM

# Every observation token group the policy knows (mla_jax.types.MODALITY_SPECS), in sequence order.
MODALITIES = tuple(spec.name for spec in MODALITY_SPECS)
# The paper's inputs (the default): the wrist camera is an option (``'wrist_image'``).
DEFAULT_MODALITIES = ("point_cloud", "image", "tactile", "state")
# Where the point tokens' centres are embedded from (``MLAConfig.point_position_embedding``):
# 'none' (the paper's tokenizer alone: absolute position reaches a token only through a linear
# embedding of each raw point), 'world' (Fourier features of the centre in the input frame) or
# 'hand' (of the centre relative to arm 0's fingertips, ``Observation.fingertip_pos``).
POINT_POSITION_EMBEDDINGS = ("none", "world", "hand")


@dataclasses.dataclass(frozen=True)
class MLAConfig:
    """Everything that fixes the policy's parameters and its token layout.

    ``action_dim`` and ``state_dim`` default to 7 per arm. ``bos_id`` is the token the policy puts
    first; it must equal the text tokenizer's ``bos_id`` (1 for LLaMA's SentencePiece model).
    ``modalities`` lists the observation token groups that exist in the sequence (a subset of
    :data:`MODALITIES`); a listed modality that is absent for a sample (``*_present`` False) still
    occupies its slots, masked out. ``point_position_embedding`` adds an embedding of each point
    token's centre to the token (:data:`POINT_POSITION_EMBEDDINGS`).
    """

    llama: LlamaConfig
    image_size: int
    patch_size: int
    num_points: int
    point_stages: tuple[tuple[int, int], ...]
    max_text_len: int
    point_widths: tuple[int, ...] = (128, 256, 512)
    num_arms: int = 1
    action_dim: Optional[int] = None
    state_dim: Optional[int] = None
    action_horizon: int = 1
    num_train_timesteps: int = 100
    num_ddim_steps: int = 4
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: str = "epsilon"
    clip_sample: bool = False
    timestep_spacing: str = "leading"
    modalities: tuple[str, ...] = DEFAULT_MODALITIES
    bos_id: int = 1
    point_position_embedding: str = "none"

    def __post_init__(self):
        if isinstance(self.llama, Mapping):
            object.__setattr__(self, "llama", LlamaConfig.from_dict(self.llama))
        if not isinstance(self.llama, LlamaConfig):
            raise ValueError(f"MLAConfig.llama must be a LlamaConfig, got {type(self.llama).__name__}")
        for name in ("image_size", "patch_size", "num_points", "max_text_len", "num_arms", "action_horizon",
                     "num_train_timesteps", "num_ddim_steps"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"MLAConfig.{name} must be a positive int, got {value!r}")
        if self.action_dim is None:
            object.__setattr__(self, "action_dim", ACTION_DIM_PER_ARM * self.num_arms)
        if self.state_dim is None:
            object.__setattr__(self, "state_dim", STATE_DIM_PER_ARM * self.num_arms)
        for name in ("action_dim", "state_dim"):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0:
                raise ValueError(f"MLAConfig.{name} must be a positive int, got {value!r}")
        if self.image_size % self.patch_size:
            raise ValueError(
                f"MLAConfig: image_size={self.image_size} is not a multiple of patch_size={self.patch_size}")
        stages = tuple(tuple(int(v) for v in s) for s in self.point_stages)
        object.__setattr__(self, "point_stages", stages)
        if not stages or any(len(s) != 2 for s in stages):
            raise ValueError(f"MLAConfig.point_stages must be a non-empty tuple of (num_centers, k), got {stages}")
        previous = self.num_points
        for i, (centers, k) in enumerate(stages):
            if not 0 < centers <= previous or not 0 < k <= previous:
                raise ValueError(
                    f"MLAConfig.point_stages[{i}]=({centers}, {k}): need 0 < num_centers <= {previous} and "
                    f"0 < k <= {previous} (the points entering this block)")
            previous = centers
        widths = tuple(int(w) for w in self.point_widths)
        object.__setattr__(self, "point_widths", widths)
        if len(widths) != len(stages) or min(widths) <= 0:
            raise ValueError(f"MLAConfig.point_widths={widths} needs one positive width per point stage {stages}")
        modalities = tuple(self.modalities)
        object.__setattr__(self, "modalities", modalities)
        unknown = [m for m in modalities if m not in MODALITIES]
        if unknown:
            raise ValueError(f"MLAConfig.modalities: unknown names {unknown}; expected a subset of {MODALITIES}")
        if len(set(modalities)) != len(modalities):
            raise ValueError(f"MLAConfig.modalities has duplicates: {modalities}")
        if not isinstance(self.bos_id, int) or not 0 <= self.bos_id < self.llama.vocab_size:
            raise ValueError(f"MLAConfig.bos_id={self.bos_id!r} must be an id in [0, {self.llama.vocab_size})")
        if self.prediction_type not in PREDICTION_TYPES:
            raise ValueError(f"MLAConfig.prediction_type={self.prediction_type!r}; choose one of {PREDICTION_TYPES}")
        if self.timestep_spacing not in TIMESTEP_SPACINGS:
            raise ValueError(f"MLAConfig.timestep_spacing={self.timestep_spacing!r}; choose one of {TIMESTEP_SPACINGS}")
        if self.point_position_embedding not in POINT_POSITION_EMBEDDINGS:
            raise ValueError(f"MLAConfig.point_position_embedding={self.point_position_embedding!r}; choose one of "
                             f"{POINT_POSITION_EMBEDDINGS}")
        if not isinstance(self.clip_sample, bool):
            raise ValueError(f"MLAConfig.clip_sample must be a bool, got {self.clip_sample!r}")
        if not 1 <= self.num_ddim_steps <= self.num_train_timesteps:
            raise ValueError(
                f"MLAConfig.num_ddim_steps={self.num_ddim_steps} must be in [1, {self.num_train_timesteps}]")
        if self.seq_len > self.llama.max_seq_len:
            raise ValueError(
                f"MLAConfig: the token sequence has {self.seq_len} tokens, more than "
                f"llama.max_seq_len={self.llama.max_seq_len}")

    @property
    def d_model(self) -> int:
        return self.llama.d_model

    def num_tokens(self, modality: str) -> int:
        """The tokens of ``modality`` in the sequence (0 when not in ``modalities``)."""
        return MODALITY[modality].num_tokens(self) if modality in self.modalities else 0

    @property
    def num_image_tokens(self) -> int:
        return self.num_tokens("image")

    @property
    def num_wrist_image_tokens(self) -> int:
        return self.num_tokens("wrist_image")

    @property
    def num_point_tokens(self) -> int:
        return self.num_tokens("point_cloud")

    @property
    def num_tactile_tokens(self) -> int:
        return self.num_tokens("tactile")

    @property
    def num_state_tokens(self) -> int:
        return self.num_tokens("state")

    @property
    def prefix_len(self) -> int:
        """Tokens before the timestep token: BOS, observations, text, state."""
        return 1 + self.max_text_len + sum(self.num_tokens(m) for m in MODALITIES)

    @property
    def seq_len(self) -> int:
        return self.prefix_len + 1 + self.action_horizon

    def replace(self, **changes: Any) -> "MLAConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """Plain Python values only (lists for tuples), for JSON beside a checkpoint."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["llama"] = self.llama.to_dict()
        out["point_stages"] = [list(s) for s in self.point_stages]
        out["point_widths"] = list(self.point_widths)
        out["modalities"] = list(self.modalities)
        return out

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "MLAConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"MLAConfig.from_dict: unknown keys {unknown}")
        values = dict(values)
        if "llama" not in values:
            raise ValueError("MLAConfig.from_dict: missing key 'llama'")
        values["llama"] = LlamaConfig.from_dict(values["llama"])
        if "point_stages" in values:
            values["point_stages"] = tuple(tuple(s) for s in values["point_stages"])
        for key in ("modalities", "point_widths"):
            if key in values:
                values[key] = tuple(values[key])
        return cls(**values)


_PRESETS = {
    "tiny": dict(image_size=28, patch_size=14, num_points=64, point_stages=((32, 8), (16, 8), (8, 8)),
                 point_widths=(32, 64, 64), max_text_len=24),
    # 80 text slots hold the byte-level prompt of the rig's instructions
    # ("In: What action should the robot take to press the stamp onto the paper?\nOut:" is 77 bytes).
    "small": dict(image_size=64, patch_size=8, num_points=512, point_stages=((256, 16), (128, 16), (64, 16)),
                  point_widths=(64, 128, 256), max_text_len=80),
    # 16 text slots hold the rig's longest instruction (11 words) with the bare prompt and the
    # 'rig_words' tokenizer (training.data.text_tokenizer); byte level it would need 51.
    "rig": dict(image_size=64, patch_size=16, num_points=256, point_stages=((128, 16), (64, 16), (32, 16)),
                point_widths=(32, 64, 128), max_text_len=16),
    # The tokenizer's paper-sized schedule (mla_jax.tokenizers.point_stages(256)).
    "7b": dict(image_size=224, patch_size=14, num_points=1024, point_stages=((512, 32), (256, 32), (256, 16)),
               point_widths=(128, 256, 512), max_text_len=64),
}

PRESET_NAMES = tuple(_PRESETS)


def mla_config(name: str, *, llama_overrides: Optional[Mapping[str, Any]] = None, **overrides: Any) -> MLAConfig:
    """The named MLA config (``tiny``, ``small``, ``7b``) with fields overridden.

    ``llama_overrides`` changes fields of the backbone preset (e.g. ``{'dtype': 'bfloat16'}``);
    ``llama=`` in ``overrides`` replaces it outright.
    """
    if name not in _PRESETS:
        raise UnknownNameError(f"unknown MLA preset {name!r}; choose one of {PRESET_NAMES}")
    fields = {f.name for f in dataclasses.fields(MLAConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"mla_config: unknown MLAConfig fields {unknown}")
    llama = overrides.pop("llama", None) or preset(name, **dict(llama_overrides or {}))
    return MLAConfig(llama=llama, **{**_PRESETS[name], **overrides})
