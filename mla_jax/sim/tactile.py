"""Fingertip tactile readings from MJX contact forces.

Each fingertip pad is one sensor with 6 values

    [F_n, F_t, cos(theta), sin(theta), F_t1, F_t2]      (newtons, except the angle terms)

computed from the total contact force the pad receives, expressed in the pad frame (the
pad site ``arm{i}_{left,right}_pad``):

* n  (site z): the pad's contact-face normal pointing *into* the pad, so pressing an object
  gives F_n > 0;
* t1 (site x): the fingertip direction (from the finger base towards its tip);
* t2 (site y): n x t1, so (t1, t2, n) is right-handed.

F_t = |(F_t1, F_t2)| and theta = atan2(F_t2, F_t1) is the tangential direction, 0 along the
fingertip (as in the Tashan-style tactile sensors); cos/sin are 0 while F_t is below
``DIRECTION_MIN_FORCE`` (0.05 N): the direction of a shear that small is jitter of a static
squeeze or a contact onset (it often flips from one control step to the next), not a slip direction, and no contact should
read as a clean zero rather than a random unit vector. The
tangential force is the friction the object exerts on the pad, so it points the way the object
slides relative to the pad.

Forces are summed over every MJX contact that involves the pad geom, decoded from the
constraint forces (pyramidal or elliptic cone, any condim) with
``mujoco.mjx._src.support.contact_force_dim`` (MJX's twin of ``mj_contactForce``); the contact frame's normal points from geom 1 to geom 2 and the
decoded force acts on geom 2, so a pad that is geom 2 receives it and a pad that is geom 1
receives its opposite. Per arm the layout is left pad then right pad: 12 values.

A pad sliding over a surface chatters (its contact opens and closes every few milliseconds),
so the environment reports the pad-frame force averaged over the last few physics substeps of
each control step (``RigEnv(tactile_window=...)``), as a sensor integrating over its sampling
period would.
"""
from __future__ import annotations

from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx
from mujoco.mjx._src import support

from mla_jax.sim.scene import ArmInfo
from mla_jax.types import TACTILE_DIM_PER_ARM

TACTILE_SATURATION = 50.0  # newtons: a pad reports at most this much normal / tangential force
# newtons of tangential force below which cos/sin(theta) read 0. The smallest shear a task means
# is the weight of a held object split between two pads (the 80 g fragile box or stamp: ~0.4 N a
# pad); sliding friction is mu F_n, several newtons. Measured over the experts' episodes
# (lift_fragile, press_stamp, wipe_board, 2 episodes each, window-averaged forces): pads out of
# contact read at most 0.0017 N of shear; in contact, steps whose shear stays under 0.05 N turn
# their direction by more than 90 degrees from one control step to the next in 6-32% of steps
# (42-100% under 0.005 N; static squeezes, contact onsets), against 1-7% above 0.2 N. 0.05 N is 30x the contact-free
# level and 8x below the lightest real load.
DIRECTION_MIN_FORCE = 0.05
_EPS = 1e-6


def pad_forces_world(m: mjx.Model, d: mjx.Data, pad_geom_ids: jax.Array) -> jax.Array:
    """Total contact force on each pad, world frame.

    pad_geom_ids: i32[P] -> f32[P, 3]
    """
    contact = d._impl.contact
    pads = pad_geom_ids[:, None]
    total = jnp.zeros((pad_geom_ids.shape[0], 3), jnp.float32)
    # MJX-JAX keeps the contact layout static (numpy ``dim``), so group contacts by condim.
    for dim in sorted({int(x) for x in np.asarray(contact.dim)}):
        force, idx = support.contact_force_dim(m, d, dim)  # f32[C, 6] contact frame, static idx[C]
        if idx.shape[0] == 0:
            continue
        frame = contact.frame[idx]  # f32[C, 3, 3], rows: normal, t1, t2
        world = jnp.einsum("ck,ckj->cj", force[:, :3], frame)  # force on geom 2
        geom = contact.geom[idx]  # i32[C, 2]
        sign = (geom[None, :, 1] == pads).astype(jnp.float32) - (geom[None, :, 0] == pads).astype(jnp.float32)
        total = total + sign @ world  # f32[P, 3]
    return total


def pad_features(
    force_pad: jax.Array, saturation: float = TACTILE_SATURATION, direction_min_force: float = DIRECTION_MIN_FORCE
) -> jax.Array:
    """Pad-frame force -> the 6 tactile values, with saturation.

    cos/sin(theta) are 0 where the (saturated) tangential force is below ``direction_min_force``
    newtons; F_t, F_t1 and F_t2 are reported as they are.
    force_pad: f32[..., 3] as (t1, t2, n) components -> f32[..., 6]
    """
    ft1, ft2, fn = force_pad[..., 0], force_pad[..., 1], force_pad[..., 2]
    fn = jnp.clip(fn, 0.0, saturation)
    ft = jnp.sqrt(ft1**2 + ft2**2 + _EPS**2) - _EPS
    scale = jnp.minimum(1.0, saturation / jnp.maximum(ft, _EPS))
    ft1, ft2, ft = ft1 * scale, ft2 * scale, ft * scale
    nonzero = ft >= max(direction_min_force, 1e-6)
    safe = jnp.sqrt(jnp.where(nonzero, ft1**2 + ft2**2, 1.0))  # the exact norm: a unit (cos, sin)
    cos = jnp.where(nonzero, ft1 / safe, 0.0)
    sin = jnp.where(nonzero, ft2 / safe, 0.0)
    return jnp.stack([fn, ft, cos, sin, ft1, ft2], -1)


def pad_frame_forces(
    m: mjx.Model, d: mjx.Data, pad_geom_ids: Sequence[int], pad_site_ids: Sequence[int]
) -> jax.Array:
    """Contact force on each pad in its tactile frame, components (t1, t2, n). -> f32[P, 3]"""
    if len(pad_geom_ids) != len(pad_site_ids):
        raise ValueError(f"pad_tactile: {len(pad_geom_ids)} pad geoms but {len(pad_site_ids)} pad sites")
    world = pad_forces_world(m, d, jnp.asarray(pad_geom_ids, jnp.int32))  # f32[P, 3]
    rot = d.site_xmat[jnp.asarray(pad_site_ids, jnp.int32)].reshape(-1, 3, 3)  # site -> world
    return jnp.einsum("pji,pj->pi", rot, world)  # R^T f


def features_from_forces(
    local: jax.Array,
    *,
    noise_std: float = 0.0,
    key: Optional[jax.Array] = None,
    saturation: float = TACTILE_SATURATION,
) -> jax.Array:
    """Pad-frame forces f32[P, 3] -> tactile values f32[P, 6], with optional Gaussian noise
    (``noise_std`` newtons, added before saturation; needs ``key``)."""
    if noise_std > 0.0:
        if key is None:
            raise ValueError("pad_tactile: noise_std > 0 needs a PRNG key")
        local = local + noise_std * jax.random.normal(key, local.shape, local.dtype)
    return pad_features(local, saturation).astype(jnp.float32)


def pad_tactile(
    m: mjx.Model,
    d: mjx.Data,
    pad_geom_ids: Sequence[int],
    pad_site_ids: Sequence[int],
    *,
    noise_std: float = 0.0,
    key: Optional[jax.Array] = None,
    saturation: float = TACTILE_SATURATION,
) -> jax.Array:
    """The 6 tactile values of each pad (geom ``pad_geom_ids[i]``, frame of site ``pad_site_ids[i]``).

    ``noise_std`` (newtons) adds Gaussian noise to the pad-frame force before saturation and
    needs ``key``. -> f32[P, 6]
    """
    local = pad_frame_forces(m, d, pad_geom_ids, pad_site_ids)
    return features_from_forces(local, noise_std=noise_std, key=key, saturation=saturation)


def arm_pad_ids(arms: Sequence[ArmInfo]) -> tuple:
    """(pad geom ids, pad site ids) of every arm, left pad then right pad."""
    pads = [g for arm in arms for g in (arm.left_pad_geom_id, arm.right_pad_geom_id)]
    sites = [s for arm in arms for s in (arm.left_pad_site_id, arm.right_pad_site_id)]
    return pads, sites


def tactile_readings(
    m: mjx.Model,
    d: mjx.Data,
    arms: Sequence[ArmInfo],
    *,
    noise_std: float = 0.0,
    key: Optional[jax.Array] = None,
    saturation: float = TACTILE_SATURATION,
) -> jax.Array:
    """Tactile values of every arm, left pad then right pad.

    m, d: MJX model and data after a physics step (the contact forces are that step's).
    -> f32[A, 12]
    """
    pads, sites = arm_pad_ids(arms)
    feats = pad_tactile(m, d, pads, sites, noise_std=noise_std, key=key, saturation=saturation)
    return feats.reshape(len(arms), TACTILE_DIM_PER_ARM)
