"""The training objective of one stage: diffusion + contrastive + future losses on one batch.

``TrainModules`` bundles the Flax modules a stage trains (the policy, and when its losses are on,
the contrastive heads and the future decoders); their parameters live side by side in one dict
``{'policy': ..., 'heads': ..., 'decoders': ...}``.

The diffusion loss sees each sample r = ``config.loss.diffusion_repeats`` times with independent
``(t, eps)``. The prefix ``[BOS][pc][img][tac][text][state]`` (almost all of the sequence) does not
depend on the noise tokens (causal attention, the suffix ``[t][x x H]`` comes last), so by default
(``config.loss.shared_prefix``) the policy's ``forward_shared`` encodes it once for the B samples
and runs the r suffixes on that prefix's KV cache: the same losses and gradients as the tiled form
for roughly 1/r of the prefix work. ``shared_prefix=False`` keeps the old form, the whole
observation tiled r times through the full sequence (``diffusion_lib.tile_batch``). Both forms
draw the same noise and timesteps from the same rng (``noise_actions``' copy-major rows).

Contrastive and future losses read the untiled batch (copy 0 of the diffusion repeats): block-k
features of the observation tokens do not depend on the noise tokens, so the other copies would
only add exact duplicates. The shared form's block features come from its single prefix pass and
its ``last_hidden`` is copy 0's full sequence, so both forms feed the heads and decoders the same.
"""
from __future__ import annotations

import dataclasses
from typing import Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections

from mla_jax.losses import contrastive as contrastive_lib
from mla_jax.losses import diffusion as diffusion_lib
from mla_jax.losses import future as future_lib
from mla_jax.model.config import MLAConfig
from mla_jax.model.decoders import FutureDecoders
from mla_jax.model.diffusion import DiffusionSchedule, make_schedule
from mla_jax.model.heads import ContrastiveHeads, ObjectPositionHead
from mla_jax.training.augment import AugmentConfig, augment_observation
from mla_jax.training.config import object_position_objects
from mla_jax.types import TACTILE_DIM_PER_ARM, Batch, Observation


@dataclasses.dataclass(frozen=True)
class TrainModules:
    policy: nn.Module
    heads: Optional[nn.Module]
    decoders: Optional[nn.Module]
    schedule: DiffusionSchedule
    model: MLAConfig
    config: ml_collections.ConfigDict
    object_head: Optional[nn.Module] = None

    @property
    def uses_object_position(self) -> bool:
        return self.object_head is not None

    @property
    def uses_contrastive(self) -> bool:
        return self.heads is not None

    @property
    def uses_future(self) -> bool:
        return self.decoders is not None

    @property
    def augment(self) -> AugmentConfig:
        return AugmentConfig.from_config(self.config)


def pc_groups(config: ml_collections.ConfigDict, model: MLAConfig) -> tuple[int, int]:
    g = int(config.loss.pc_num_groups) or max(model.num_points // 16, 1)
    m = int(config.loss.pc_group_size)
    if g > model.num_points or m > model.num_points:
        raise ValueError(
            f"config.loss.pc_num_groups={g} / pc_group_size={m} exceed num_points={model.num_points}")
    return g, m


def build_modules(config: ml_collections.ConfigDict, model: MLAConfig, policy: nn.Module = None) -> TrainModules:
    """The modules a stage trains. ``policy`` defaults to :class:`mla_jax.model.policy.MLAPolicy`."""
    if policy is None:
        from mla_jax.model.policy import MLAPolicy

        policy = MLAPolicy(model)
    dtype = jnp.bfloat16 if config.model.dtype == "bfloat16" else jnp.float32
    heads = None
    if config.loss.contrastive_weight > 0:
        heads = ContrastiveHeads(hidden_dim=model.d_model, out_dim=int(config.heads.out_dim), dtype=dtype)
    decoders = None
    if max(config.loss.future_image_weight, config.loss.future_point_cloud_weight,
           config.loss.future_tactile_weight) > 0:
        g, m = pc_groups(config, model)
        decoders = FutureDecoders(
            num_patches=(model.image_size // model.patch_size) ** 2, patch_size=model.patch_size,
            num_groups=g, group_size=m, num_arms=model.num_arms, tactile_dim=TACTILE_DIM_PER_ARM,
            width=int(config.decoders.width), num_layers=int(config.decoders.num_layers),
            num_heads=int(config.decoders.num_heads), dtype=dtype)
    objects = object_position_objects(config)
    object_head = ObjectPositionHead(objects, hidden_dim=model.d_model, dtype=dtype) if objects else None
    schedule = make_schedule(model.num_train_timesteps, model.beta_schedule)
    return TrainModules(policy, heads, decoders, schedule, model, config, object_head)


def stage_observation(obs: Observation, inputs) -> Observation:
    """Marks the modalities a stage does not feed as absent (zeros + mask, the reserved tokens)."""
    return obs.keep_only(inputs)


def _apply(module, params, *args):
    return module.apply({"params": params}, *args)


def compute_losses(modules: TrainModules, params: dict, batch: Batch, rng: jax.Array):
    """Total loss and a dict of its named parts (f32 scalars) for one batch.

    ``config.loss.shared_prefix`` (default True) picks the shared-prefix pass (the policy's
    ``forward_shared``) over tiling the batch r times; see the module docstring.
    """
    cfg = modules.config
    model = modules.model
    # augmented before staging, so a withheld modality stays exactly the zeros evaluation feeds;
    # an independent stream from the diffusion noise's (which draws from rng itself)
    obs = augment_observation(jax.random.fold_in(rng, 0x5A4D), batch.observation, modules.augment)
    obs = stage_observation(obs, cfg.inputs)
    b = obs.batch_size
    r = int(cfg.loss.diffusion_repeats)
    noised = diffusion_lib.noise_actions(rng, modules.schedule, batch.actions, r)  # [r * B], copy-major
    if cfg.loss.get("shared_prefix", True):
        if not hasattr(modules.policy, "forward_shared"):
            raise ValueError(f"config.loss.shared_prefix=True needs a policy with forward_shared; "
                             f"{type(modules.policy).__name__} has none (set it to False)")

        def per_sample(x):  # [r * B, ...] (row k * B + b) -> [B, r, ...]
            return jnp.swapaxes(x.reshape((r, b) + x.shape[1:]), 0, 1)

        out = modules.policy.apply({"params": params["policy"]}, obs, per_sample(noised.noisy_actions),
                                   per_sample(noised.timesteps), method="forward_shared")
        pred = jnp.swapaxes(out.prediction, 0, 1).reshape(noised.noise.shape)  # back to copy-major rows
    else:
        out = _apply(modules.policy, params["policy"], diffusion_lib.tile_batch(obs, r),
                     noised.noisy_actions, noised.timesteps)
        pred = out.prediction
    # Below, out's observation fields have B rows (shared) or r * B copy-major rows (tiled): [:b] is copy 0.
    target = diffusion_lib.diffusion_target(modules.schedule, batch.actions, noised, r, model.prediction_type)
    l_diff = diffusion_lib.diffusion_loss(pred, target, diffusion_lib.tile_batch(batch.action_mask, r))
    metrics = {"diffusion": l_diff}
    total = cfg.loss.diffusion_weight * l_diff

    if modules.uses_contrastive:
        feats = _apply(modules.heads, params["heads"], {
            "image": out.image_features[:b],
            "point_cloud": out.point_features[:b],
            "tactile": out.tactile_features[:b],
        })
        positives = contrastive_lib.contrastive_positives(
            obs, out.point_centers[:b], image_hw=(model.image_size, model.image_size),
            patch_size=model.patch_size)
        present = {"image": obs.image_present, "point_cloud": obs.point_cloud_present,
                   "tactile": obs.tactile_present}
        parts = contrastive_lib.contrastive_loss(
            feats, positives, temperature=float(cfg.loss.temperature),
            img_pc_form=cfg.loss.img_pc_form, combine=cfg.loss.combine,
            level=cfg.loss.contrastive_level, present=present)
        metrics.update({f"contrastive/{k}": v for k, v in parts.items() if k != "contrastive"})
        metrics["contrastive"] = parts["contrastive"]
        total = total + cfg.loss.contrastive_weight * parts["contrastive"]

    if modules.uses_future:
        if batch.future is None:
            raise ValueError("the future-prediction losses need batch.future (next-keyframe targets)")
        fut = batch.future
        pred = _apply(modules.decoders, params["decoders"], out.last_hidden[:b], out.token_mask[:b])
        present = fut.present
        l_img = future_lib.image_future_loss(
            pred["image"], fut.image, fut.foreground, present & obs.image_present, model.patch_size)
        g, m = pc_groups(cfg, model)
        centers, local = future_lib.group_target_points(fut.point_cloud, g, m)
        l_pc = future_lib.point_cloud_future_loss(
            pred["pc_centers"], pred["pc_local"], centers, local, present & obs.point_cloud_present)
        l_tac = future_lib.tactile_future_loss(
            pred["tactile"], fut.tactile, present & obs.tactile_present)
        metrics.update({"future/image": l_img, "future/point_cloud": l_pc, "future/tactile": l_tac})
        total = (total + cfg.loss.future_image_weight * l_img
                 + cfg.loss.future_point_cloud_weight * l_pc + cfg.loss.future_tactile_weight * l_tac)
    if modules.uses_object_position:
        target = batch.object_position
        objects = modules.object_head.num_objects
        if target is None or target.shape[1:] != (objects, 3):
            raise ValueError(f"the object-position loss needs batch.object_position f32[B, {objects}, 3] "
                             f"(config.loss.num_objects={objects}), got "
                             f"{None if target is None else tuple(target.shape)}")
        prefix = model.prefix_len  # the observation's tokens: the head must find the objects there
        pred = _apply(modules.object_head, params["object_head"], out.last_hidden[:b, :prefix],
                      out.token_mask[:b, :prefix])
        l_obj = jnp.mean(jnp.square(pred - target.astype(jnp.float32)))
        metrics["object_position"] = l_obj
        total = total + cfg.loss.object_position_weight * l_obj
    metrics["loss"] = total
    return total, metrics
