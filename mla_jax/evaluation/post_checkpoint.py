"""A post-training checkpoint as the prediction forward needs it: weights with the future
decoders, the run's config over today's defaults, the rebuilt modules, statistics, tokenizer."""
from __future__ import annotations

import dataclasses
import pathlib
from typing import Any, Optional


class NotPostTrainedError(ValueError):
    """The checkpoint has no trained future decoders (its stage is not 'post')."""


@dataclasses.dataclass
class PostCheckpoint:
    """What the prediction forward needs from a post-training checkpoint."""

    path: pathlib.Path
    step: int
    train_config: Any  # ml_collections.ConfigDict of the run
    model: Any  # MLAConfig
    modules: Any  # mla_jax.training.objective.TrainModules
    params: dict  # {'policy': ..., 'decoders': ..., maybe 'heads': ...} (raw Flax params)
    statistics: Optional[dict]  # {dataset name: DatasetStatistics} or None
    tokenizer: Any  # text tokenizer or None


def load_post_checkpoint(path) -> PostCheckpoint:
    """A post-training workdir (its latest step) or ``checkpoints/<step>`` folder -> PostCheckpoint.

    Like :func:`mla_jax.training.checkpoints.load_checkpoint`, but also keeps the decoders'
    parameters and the run's training config (from which the modules are rebuilt). Raises
    :class:`NotPostTrainedError` naming the checkpoint and its stage when it has no decoders.
    """
    from mla_jax.model.config import MLAConfig
    from mla_jax.training import checkpoints as ckpt_lib
    from mla_jax.training.objective import build_modules

    params, meta, step, _ = ckpt_lib.read_weights(path)
    saved = meta["train_config"]
    stage = saved.get("stage", "?")
    where = f"{pathlib.Path(path)} (step {step})"
    if stage != "post":
        raise NotPostTrainedError(
            f"checkpoint {where} is from training stage {stage!r}: next-keyframe predictions need a "
            "post-trained checkpoint (stage 'post', which trains the future decoders)")
    train_cfg = _with_defaults(saved)
    model = MLAConfig.from_dict(meta["model_config"])
    modules = build_modules(train_cfg, model)
    if not modules.uses_future or "decoders" not in params:
        raise NotPostTrainedError(
            f"checkpoint {where} is from stage 'post' but has no future decoders "
            f"(params hold {sorted(params)}; the future loss weights are "
            f"{train_cfg.loss.future_image_weight}/{train_cfg.loss.future_point_cloud_weight}/"
            f"{train_cfg.loss.future_tactile_weight})")
    return PostCheckpoint(
        path=pathlib.Path(path), step=step, train_config=train_cfg, model=model, modules=modules,
        params=params, statistics=ckpt_lib.stats_from_json(meta.get("dataset_statistics")),
        tokenizer=ckpt_lib.deserialize_tokenizer(meta.get("tokenizer")))


def _with_defaults(saved: dict):
    """The run's saved config over today's defaults of its stage (keys added since keep defaults)."""
    import ml_collections

    from mla_jax.training.config import default_config

    def merge(node, values):
        for key, value in values.items():
            if isinstance(value, dict) and key in node and isinstance(node[key], ml_collections.ConfigDict):
                merge(node[key], value)
            else:
                with node.unlocked():
                    node[key] = tuple(value) if isinstance(value, list) else value

    config = default_config(saved["stage"])
    merge(config, saved)
    return config
