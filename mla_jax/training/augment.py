"""Training-time observation augmentation, inside the jitted step (pure functions of an rng).

With a hundred demonstrations a policy can fit every training frame and still fail on a new
reset: it keys on the exact pixels and points it saw. The augmentations here perturb what the
camera and the depth sensor report without changing what the scene is:

* ``image_shift`` (DrQ's random shift, Kostrikov et al. 2020; Diffusion Policy's random crop):
  the image is padded by ``image_shift`` pixels (edge replicated) and cropped back at a random
  offset per sample. The camera intrinsics move with the crop (``cx -= dx``, ``cy -= dy``), so a
  world point still projects onto the pixel that now shows it: the token-level contrastive
  positives, which project the point-cloud centres into patches, stay correct.
* ``point_jitter``: Gaussian noise of this standard deviation (metres) on every point. The cloud
  is not translated or rotated: its coordinates are world-frame, as the state's hand pose is,
  and the policy needs both in one frame to reach for an object.
* ``state_noise``: Gaussian noise of this standard deviation (normalized units) on the state
  token, so the policy sees slightly-off proprioception, as it does after its own errors.

All are off by default (0); ``config.augment`` in the training config sets them. They are
applied to the model's inputs only; the next-keyframe targets of the future losses and the
action targets are left as recorded.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from mla_jax.errors import ConfigError
from mla_jax.types import Observation


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """image_shift: pixels (int >= 0); point_jitter: metres; state_noise: normalized units."""

    image_shift: int = 0
    point_jitter: float = 0.0
    state_noise: float = 0.0

    def __post_init__(self):
        shift = self.image_shift
        if isinstance(shift, bool) or not isinstance(shift, int) or shift < 0:
            raise ConfigError(f"config.augment.image_shift must be a non-negative integer (pixels), got {shift!r}")
        for name in ("point_jitter", "state_noise"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
                raise ConfigError(f"config.augment.{name} must be a number >= 0, got {value!r}")

    @classmethod
    def from_config(cls, config) -> "AugmentConfig":
        """A training config's ``augment`` block (configs written before it existed: no augmentation)."""
        a = config.get("augment") or {}
        return cls(image_shift=a.get("image_shift", 0), point_jitter=a.get("point_jitter", 0.0),
                   state_noise=a.get("state_noise", 0.0))

    @property
    def active(self) -> bool:
        return self.image_shift > 0 or self.point_jitter > 0 or self.state_noise > 0


def shift_images(rng: jax.Array, image: jax.Array, intrinsics: jax.Array, pad: int) -> tuple[jax.Array, jax.Array]:
    """Random shift of each image by up to ``pad`` pixels per axis, intrinsics moved along.

    image f32[B, H, W, C], intrinsics f32[B, 3, 3] -> (same shapes). Sample b's output pixel
    (r, c) is input pixel (r + dy_b, c + dx_b), clamped to the border, with integer dx, dy drawn
    uniformly from [-pad, pad].
    """
    b, h, w, _ = image.shape
    offsets = jax.random.randint(rng, (b, 2), -pad, pad + 1)  # (dy, dx) per sample
    padded = jnp.pad(image, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")

    def crop(img, off):
        return jax.lax.dynamic_slice(img, (off[0] + pad, off[1] + pad, 0), (h, w, img.shape[-1]))

    shifted = jax.vmap(crop)(padded, offsets)
    # pixel u of the crop is pixel u + dx of the original: a point at u_old now sits at u_old - dx
    shift = jnp.zeros_like(intrinsics).at[:, 0, 2].set(offsets[:, 1]).at[:, 1, 2].set(offsets[:, 0])
    return shifted, intrinsics - shift


def augment_observation(rng: jax.Array, obs: Observation, config: AugmentConfig) -> Observation:
    """The observation with ``config``'s augmentations drawn from ``rng`` (unchanged when none is on)."""
    if not config.active:
        return obs
    k_img, k_pc, k_state = jax.random.split(rng, 3)
    changes = {}
    if config.image_shift > 0:
        changes["image"], changes["intrinsics"] = shift_images(k_img, obs.image, obs.intrinsics,
                                                               int(config.image_shift))
        if obs.wrist_image.shape[1] > 1:  # not the absent placeholder; its own shift (another camera)
            changes["wrist_image"], _ = shift_images(jax.random.fold_in(k_img, 1), obs.wrist_image, obs.intrinsics,
                                                     int(config.image_shift))
    if config.point_jitter > 0:
        noise = config.point_jitter * jax.random.normal(k_pc, obs.point_cloud.shape, obs.point_cloud.dtype)
        changes["point_cloud"] = obs.point_cloud + noise
    if config.state_noise > 0:
        noise = config.state_noise * jax.random.normal(k_state, obs.state.shape, obs.state.dtype)
        changes["state"] = obs.state + noise
    return obs.replace(**changes)
