"""MuJoCo C set-ups the rig's grip tests share (no MJX compile)."""
from typing import Optional

import mujoco
import numpy as np


def pinch_at_home(m: mujoco.MjModel, scene, free_adr: int, below_tcp: float, finger_target: float,
                  quat: Optional[np.ndarray] = None) -> mujoco.MjData:
    """An ``MjData`` of model ``m`` at the home posture, the arm's servos holding it, arm 0's gripper
    commanded to ``finger_target`` metres a finger, and the free body at qpos address ``free_adr``
    placed ``below_tcp`` metres under the tcp with orientation ``quat`` (default: the tcp's), so
    the pads close on it as the simulation runs."""
    d = mujoco.MjData(m)
    d.qpos[:] = scene.home_qpos
    arm = scene.arms[0]
    for a in scene.arms:  # hold the arm where it is
        d.ctrl[list(a.arm_actuator_ids)] = d.qpos[list(a.joint_qpos_adr[:7])]
    d.ctrl[arm.gripper_actuator_id] = finger_target
    mujoco.mj_forward(m, d)
    tcp = m.site(arm.tcp_site_id)
    d.qpos[free_adr:free_adr + 3] = d.site_xpos[tcp.id] - np.array([0.0, 0.0, below_tcp])
    if quat is None:
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, d.site_xmat[tcp.id].copy())
    d.qpos[free_adr + 3:free_adr + 7] = quat
    mujoco.mj_forward(m, d)
    return d
