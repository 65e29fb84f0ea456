"""Pure-JAX helpers the rig's tasks share: contact forces between geom sets, object poses, sampling."""
from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx


def contact_normal_force(d: mjx.Data, geoms_a: Sequence[int], geoms_b: Sequence[int]) -> jax.Array:
    """Total normal force (newtons) of the contacts between any geom of ``geoms_a`` and any of ``geoms_b``.

    Decodes MJX's pyramidal-cone constraint forces the way ``mj_contactForce`` does: the
    normal force of a condim-c contact is the sum of its 2(c-1) pyramid-edge forces (one
    row for condim 1). The scene uses the pyramidal cone for every contact
    (``mla_jax.sim.scene``), so no model is needed. -> f32[]
    """
    contact = d._impl.contact
    adr = np.asarray(contact.efc_address)
    dims = np.asarray(contact.dim)
    if adr.shape[0] == 0:
        return jnp.zeros((), jnp.float32)
    a = jnp.asarray(np.asarray(geoms_a, np.int32))
    b = jnp.asarray(np.asarray(geoms_b, np.int32))
    total = jnp.zeros((), jnp.float32)
    # Group contacts by condim: each group's pyramid rows are a static slice pattern.
    for dim in np.unique(dims[adr >= 0]):
        idx = np.where((adr >= 0) & (dims == dim))[0]
        rows = adr[idx, None] + np.arange(1 if dim == 1 else 2 * (dim - 1))[None]
        fn = d._impl.efc_force[rows].sum(-1)  # f32[C]
        g = contact.geom[idx]  # i32[C, 2]
        in_a0, in_a1 = jnp.isin(g[:, 0], a), jnp.isin(g[:, 1], a)
        in_b0, in_b1 = jnp.isin(g[:, 0], b), jnp.isin(g[:, 1], b)
        mask = (in_a0 & in_b1) | (in_a1 & in_b0)
        total = total + jnp.sum(jnp.where(mask, fn, 0.0))
    return total.astype(jnp.float32)


def free_joint_qpos_adr(model: mujoco.MjModel, body_id: int) -> int:
    """qpos address of the free joint of body ``body_id`` (7 numbers: xyz then quaternion wxyz)."""
    jnt = int(model.body_jntadr[body_id])
    if jnt < 0 or model.jnt_type[jnt] != mujoco.mjtJoint.mjJNT_FREE:
        raise ValueError(f"body {model.body(body_id).name!r} has no free joint")
    return int(model.jnt_qposadr[jnt])


def yaw_quat(yaw: jax.Array) -> jax.Array:
    """Quaternion (w, x, y, z) of a rotation by ``yaw`` about world z. -> f32[4]"""
    return jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])


def body_yaw(d: mjx.Data, body_id: int) -> jax.Array:
    """Heading (rad) of a body's x axis projected on the table plane. -> f32[]"""
    mat = d.xmat[body_id].reshape(3, 3)
    return jnp.arctan2(mat[1, 0], mat[0, 0])


def body_up(d: mjx.Data, body_id: int) -> jax.Array:
    """World direction of a body's local z axis. -> f32[3]"""
    return d.xmat[body_id].reshape(3, 3)[:, 2]


def uniform(key: jax.Array, low: Sequence[float], high: Sequence[float]) -> jax.Array:
    """Uniform sample in the box [low, high]. -> f32[len(low)]"""
    low, high = jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32)
    return jax.random.uniform(key, low.shape, jnp.float32, low, high)


def place_free_body(qpos: jax.Array, adr: int, pos: jax.Array, yaw: jax.Array) -> jax.Array:
    """Writes a free body's position and heading into ``qpos`` (at qpos address ``adr``). -> f32[nq]"""
    return qpos.at[adr : adr + 3].set(pos).at[adr + 3 : adr + 7].set(yaw_quat(yaw))


@dataclasses.dataclass(frozen=True)
class SpringJoint:
    """A preloaded slide-joint spring between a child body and the rest of its object, as
    compiled: its ids and nominal constants (plain numbers, read once by a task's ``lookup``)."""

    joint: int
    qpos_adr: int
    dof: int
    stiffness: float  # N/m as compiled (the nominal spring)
    damping: float  # N s/m
    armature: float  # kg
    reduced_mass: float  # kg: the child against the rest of the object, the spring's vibrating mass

    @classmethod
    def of(cls, model: mujoco.MjModel, joint_name: str, object_body: int) -> "SpringJoint":
        j = model.joint(joint_name).id
        dof, child = int(model.jnt_dofadr[j]), int(model.jnt_bodyid[j])
        m_child = float(model.body_subtreemass[child])
        m_rest = float(model.body_subtreemass[object_body]) - m_child
        return cls(joint=int(j), qpos_adr=int(model.jnt_qposadr[j]), dof=dof,
                   stiffness=float(model.jnt_stiffness[j]), damping=float(model.dof_damping[dof]),
                   armature=float(model.dof_armature[dof]), reduced_mass=m_child * m_rest / (m_child + m_rest))

    def fields(self, model, stiffness: jax.Array, preload: float) -> dict:
        """The ``mjx.Model`` (or ``MjModel``) fields that give the spring ``stiffness`` (N/m, f32[])
        with the same ``preload`` (N at rest): ``jnt_stiffness`` and the rest position
        ``qpos_spring``, and, for springs stiffer than the nominal, the dof's ``dof_armature``
        grown so that the natural frequency stays the nominal spring's (an 8x stiffer spring at
        the nominal armature rings at ~340 rad/s, which the rig's 5 ms step does not integrate:
        a free object pushed down on it bounces), with ``dof_damping`` keeping the damping ratio.
        Both are dynamic only: the force at a compression c stays preload + stiffness c."""
        ratio = stiffness / self.stiffness
        nominal = self.reduced_mass + self.armature
        inertia = nominal * jnp.maximum(ratio, 1.0)  # the spring mode's effective mass
        return {
            "jnt_stiffness": jnp.asarray(model.jnt_stiffness).at[self.joint].set(stiffness),
            "qpos_spring": jnp.asarray(model.qpos_spring).at[self.qpos_adr].set(-preload / stiffness),
            "dof_armature": jnp.asarray(model.dof_armature).at[self.dof].set(inertia - self.reduced_mass),
            "dof_damping": jnp.asarray(model.dof_damping).at[self.dof].set(
                self.damping * jnp.sqrt(ratio * inertia / nominal)),
        }


def log_uniform(key: jax.Array, low: float, high: float) -> jax.Array:
    """One draw, log-uniform on [low, high]. -> f32[]"""
    lo, hi = jnp.log(jnp.asarray((low, high), jnp.float32))
    return jnp.exp(jax.random.uniform(key, (), minval=lo, maxval=hi))
