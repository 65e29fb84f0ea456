"""End-effector actions -> joint position targets, by damped-least-squares IK on MJX Jacobians.

The action of one arm is 7 numbers: delta xyz of the end effector (the ``arm{i}_tcp`` site)
in metres in the world frame, delta Euler angles (extrinsic xyz, the same angles as the
state's rpy) in radians, and the gripper command in [0, 1] (1 = fully open, 0 = closed).
The target pose is ``p + dp`` and ``R(rpy + drpy)`` where ``p, rpy`` are the measured pose at
the control step, so actions are differences of consecutive states (what demonstrations
record; wrap Euler differences with ``wrap_angle``). Two arms concatenate: 14 numbers.

The joint targets come from a few Gauss-Newton steps of damped least squares,

    dq = J^T (J J^T + lambda^2 I)^-1 e,   e = [p_target - p, log(R_target R^T)],

re-linearised at each step by re-running MJX kinematics on the candidate posture, so a
5 cm move lands within about a millimetre instead of the few millimetres of one linear step.
Targets are clipped to the joint limits and fed to the arm's position servos.

Since targets are relative to the measured pose, a zero action under load lets the arm sag a
little further each step (about 0.5 mm per step holding half of a 1.5 kg box): experts that
hold a load steer to absolute poses (see ``mla_jax.sim.experts.bimanual_lift``). It also makes a
steady step into a surface a force command: the servos settle where their give under the load
equals the step, so the load is about the arm's stiffness times the step whatever gives on the
other side (on press_stamp_hidden's springs of 250 to 2000 N/m, a held 1.5 mm step pressed 97 of 100
episodes into the 4-8 N band, with the task on this reference).

``reference="command"`` (a task's ``action_reference``) adds the action to the commanded pose
instead: the pose of the servos' current joint targets (``ctrl``), as a robot's Cartesian
interface adds deltas to its desired pose. A held step then keeps pushing the command into the
surface, and the load grows with what gives there: a press must be ended on what it feels. The
command is kept within ``MAX_COMMAND_LEAD`` of the measured pose (a blocked arm does not wind up
without bound).
"""
from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
from mujoco import mjx

from mla_jax.geometry import euler_to_matrix, matrix_to_euler
from mla_jax.sim.scene import ARM_JOINTS, FINGER_RANGE, ArmInfo

MAX_DELTA_POS = 0.05  # metres per control step; larger commands are scaled down
MAX_DELTA_ROT = 0.3  # radians per control step, per Euler angle
IK_DAMPING = 0.05
IK_ITERATIONS = 2
MAX_COMMAND_LEAD = 0.02  # metres the commanded tcp may lead the measured one (reference="command")
ACTION_REFERENCES = ("measured", "command")


# The project's one Euler convention (extrinsic x-y-z, R = Rz Ry Rx), shared with the data side.
euler_xyz_to_mat = euler_to_matrix
mat_to_euler_xyz = matrix_to_euler


def wrap_angle(x: jax.Array) -> jax.Array:
    """Angles wrapped into [-pi, pi): use it for Euler deltas between states. -> same shape"""
    return (x + jnp.pi) % (2.0 * jnp.pi) - jnp.pi


def rotation_log(mat: jax.Array) -> jax.Array:
    """Rotation vector (axis * angle) of a rotation matrix; accurate for angles below ~3 rad.

    mat: f32[3, 3] -> f32[3]
    """
    cos = jnp.clip((jnp.trace(mat) - 1.0) / 2.0, -1.0, 1.0)
    angle = jnp.arccos(cos)
    vee = 0.5 * jnp.array([mat[2, 1] - mat[1, 2], mat[0, 2] - mat[2, 0], mat[1, 0] - mat[0, 1]])
    sin = jnp.sin(angle)
    # angle / sin(angle) -> 1 as the angle -> 0; the guard keeps the gradient finite there.
    scale = jnp.where(sin > 1e-4, angle / jnp.where(sin > 1e-4, sin, 1.0), 1.0 + angle**2 / 6.0)
    return vee * scale


def tcp_pose(data: mjx.Data, arm: ArmInfo) -> tuple:
    """World position f32[3] and rotation f32[3, 3] of the arm's end-effector site."""
    return data.site_xpos[arm.tcp_site_id], data.site_xmat[arm.tcp_site_id].reshape(3, 3)


def gripper_opening(data: mjx.Data, arm: ArmInfo) -> jax.Array:
    """Finger opening in [0, 1] (1 = open), from the first finger joint. -> f32[]"""
    return jnp.clip(data.qpos[arm.joint_qpos_adr[ARM_JOINTS]] / FINGER_RANGE, 0.0, 1.0)


def arm_state(data: mjx.Data, arms: Sequence[ArmInfo]) -> jax.Array:
    """Per arm: tcp xyz, Euler rpy (extrinsic xyz), gripper opening; concatenated. -> f32[A*7]"""
    parts = []
    for arm in arms:
        pos, mat = tcp_pose(data, arm)
        parts += [pos, mat_to_euler_xyz(mat), gripper_opening(data, arm)[None]]
    return jnp.concatenate(parts).astype(jnp.float32)


def clip_action(action: jax.Array) -> jax.Array:
    """Bounds one arm's action: |dp| <= MAX_DELTA_POS (direction kept), |drpy_i| <= MAX_DELTA_ROT,
    gripper in [0, 1]. action: f32[7] -> f32[7]"""
    dp = action[:3]
    norm = jnp.linalg.norm(dp)
    dp = dp * jnp.minimum(1.0, MAX_DELTA_POS / jnp.maximum(norm, 1e-9))
    drpy = jnp.clip(action[3:6], -MAX_DELTA_ROT, MAX_DELTA_ROT)
    return jnp.concatenate([dp, drpy, jnp.clip(action[6:7], 0.0, 1.0)])


def clip_actions(action: jax.Array, num_arms: int) -> jax.Array:
    """``clip_action`` for each arm of ``action: f32[A*7]`` -> f32[A*7] (what the rig executes)."""
    return jnp.concatenate([clip_action(action[7 * i : 7 * i + 7]) for i in range(num_arms)])


def _dls_step(m: mjx.Model, d: mjx.Data, arm: ArmInfo, p_target, r_target) -> jax.Array:
    pos, mat = tcp_pose(d, arm)
    err = jnp.concatenate([p_target - pos, rotation_log(r_target @ mat.T)])
    jacp, jacr = mjx.jac(m, d, pos, arm.hand_body_id)  # f32[nv, 3] each
    cols = jnp.array(arm.joint_dof_adr[:ARM_JOINTS])
    jac = jnp.concatenate([jacp[cols].T, jacr[cols].T], 0)  # f32[6, 7]
    jjt = jac @ jac.T + IK_DAMPING**2 * jnp.eye(6)
    return jac.T @ jnp.linalg.solve(jjt, err)


def ik_targets(m: mjx.Model, d: mjx.Data, arms: Sequence[ArmInfo], action: jax.Array, *,
               reference: str = "measured") -> tuple:
    """Joint position targets reaching each arm's commanded pose.

    Args:
      m, d: MJX model and data with kinematics up to date (as after ``mjx.step``).
      arms: the scene's ``ArmInfo`` per arm.
      action: f32[A*7], see the module docstring.
      reference: what the action is added to: "measured", the tcp pose of ``d``; "command", the tcp
        pose of the arm joints' current targets (``d.ctrl``), kept within ``MAX_COMMAND_LEAD``
        of the measured position.

    Returns:
      ``(arm_targets f32[A, 7], finger_targets f32[A])`` in radians / metres.
    """
    num_arms = len(arms)
    if action.shape != (num_arms * 7,):
        raise ValueError(f"action must have shape ({num_arms * 7},) for {num_arms} arm(s), got {action.shape}")
    if reference not in ACTION_REFERENCES:
        raise ValueError(f"reference must be one of {ACTION_REFERENCES}, got {reference!r}")
    acts = clip_actions(action, num_arms).reshape(num_arms, 7)
    qadr = [jnp.array(arm.joint_qpos_adr[:ARM_JOINTS]) for arm in arms]
    lo = [jnp.array([r[0] for r in arm.joint_range]) for arm in arms]
    hi = [jnp.array([r[1] for r in arm.joint_range]) for arm in arms]
    qpos, dk = d.qpos, d
    if reference == "command":  # the posture the servos are driving to: its kinematics
        for i, arm in enumerate(arms):
            qpos = qpos.at[qadr[i]].set(d.ctrl[jnp.array(arm.arm_actuator_ids)])
        dk = mjx.com_pos(m, mjx.kinematics(m, d.replace(qpos=qpos)))
    goals = []
    for arm, a in zip(arms, acts):
        pos, mat = tcp_pose(dk, arm)
        if reference == "command":
            measured = tcp_pose(d, arm)[0]
            lead = pos - measured
            pos = measured + lead * jnp.minimum(1.0, MAX_COMMAND_LEAD / jnp.maximum(jnp.linalg.norm(lead), 1e-9))
        goals.append((pos + a[:3], euler_xyz_to_mat(mat_to_euler_xyz(mat) + a[3:6])))
    for it in range(IK_ITERATIONS):
        if it > 0:
            # Re-linearise at the candidate posture (positions only; velocities are irrelevant).
            dk = mjx.com_pos(m, mjx.kinematics(m, d.replace(qpos=qpos)))
        for i, arm in enumerate(arms):
            dq = _dls_step(m, dk, arm, *goals[i])
            q = jnp.clip(qpos[qadr[i]] + dq, lo[i], hi[i])
            qpos = qpos.at[qadr[i]].set(q)
    arm_targets = jnp.stack([qpos[qadr[i]] for i in range(num_arms)])
    finger_targets = jnp.stack([a[6] * FINGER_RANGE for a in acts])
    return arm_targets, finger_targets


def apply_targets(d: mjx.Data, arms: Sequence[ArmInfo], arm_targets: jax.Array, finger_targets: jax.Array):
    """Writes the targets into ``ctrl`` (position servos). -> mjx.Data"""
    ctrl = d.ctrl
    for i, arm in enumerate(arms):
        ctrl = ctrl.at[jnp.array(arm.arm_actuator_ids)].set(arm_targets[i])
        ctrl = ctrl.at[arm.gripper_actuator_id].set(finger_targets[i])
    return d.replace(ctrl=ctrl)
