"""Scripted expert for ``bimanual_lift``: both hands take a handle, confirm the grips by touch,
lift together while levelling the box."""
from __future__ import annotations

from typing import Sequence

import jax.numpy as jnp

from mla_jax.sim.env import RigEnv, SimState
from mla_jax.sim.experts.base import (Expert, ExpertState, advance, move_action, select, tcp, weaker_pad, wrap_angle,
                                      wrap_half)
from mla_jax.sim.tasks import bimanual_lift as task_mod
from mla_jax.sim.tasks._common import body_yaw

APPROACH = 0.06  # metres above the handle before descending
GRIP_CONFIRM = 5.0  # newtons on both pads of both hands before lifting
CLOSE_TIMEOUT = 8  # control steps: lift anyway (a missed grip then shows as a failed lift)
LIFT_Z = task_mod.GRASP_Z + task_mod.BOX_HALF[2] + task_mod.LIFT_HEIGHT + 0.035  # tcp height when lifted
LEVEL_GAIN = 0.5  # per step, of the handles' height difference, taken off the higher hand's rise


def make_expert(env: RigEnv, active_arms: Sequence[int] = (0, 1)) -> Expert:
    """Each arm goes above the handle on its side (arm 0, at y > 0, takes the handle at larger
    y), matches the box heading, descends and closes; once both hands read ``GRIP_CONFIRM`` on
    both pads (a force rule on the tactile normal forces) they rise together to ``LIFT_Z``,
    the higher hand slowed by the handles' height difference so the box stays level, and hold
    there.

    ``active_arms`` drives only those arms through the same script (the others stay at home,
    open, and their readings are ignored): ``(0,)`` is a one-handed attempt."""
    names = ("above", "descend", "close", "lift", "done")
    arms = env.scene.arms
    body = env.scene.object_body_ids["box"]
    active_arms = tuple(active_arms)
    active = jnp.array([i in active_arms for i in range(len(arms))])
    both = all(i in active_arms for i in range(len(arms)))
    local = jnp.array([[0.0, task_mod.HANDLE_OFFSET, task_mod.GRASP_Z], [0.0, -task_mod.HANDLE_OFFSET, task_mod.GRASP_Z]])

    def act(es: ExpertState, sim: SimState):
        d = sim.data
        poses = [tcp(sim, arm) for arm in arms]
        pos = jnp.stack([p for p, _ in poses])  # f32[2, 3]
        rpy = jnp.stack([r for _, r in poses])
        centre, rot = d.xpos[body], d.xmat[body].reshape(3, 3)
        handles = centre + local @ rot.T  # f32[2, 3] world grasp points on the two stems
        # Arm 0 stands at y = +0.3: it takes whichever handle lies at larger y.
        swap = handles[1, 1] > handles[0, 1]
        handles = jnp.where(swap, handles[::-1], handles)
        yaw = wrap_half(body_yaw(d, body))
        target_yaw = jnp.where(es.phase <= 1, yaw, es.memory[0])
        grip = jnp.stack([weaker_pad(sim, a) for a in range(len(arms))])  # f32[2]
        # Levelling: the hand whose handle is higher rises slower.
        dz = handles[:, 2] - jnp.mean(handles[:, 2]) if both else jnp.zeros(2)
        lift = jnp.stack([pos[:, 0], pos[:, 1], jnp.minimum(LIFT_Z, pos[:, 2] + 0.015 - LEVEL_GAIN * jnp.maximum(dz, 0.0))], 1)
        # Holding: the absolute lift height, so the arms' sag under the load is corrected each step
        # (a target at the measured pose would let it accumulate).
        hold = pos.at[:, 2].set(LIFT_Z)
        targets = jnp.stack([handles + jnp.array([0.0, 0.0, APPROACH]), handles, pos, lift, hold])  # f32[K, 2, 3]
        target = select(es.phase, targets)
        err = jnp.linalg.norm(target - pos, axis=1)  # f32[2]
        all_ = lambda x: jnp.all(x | ~active)  # every active arm
        yaw_ok = all_(jnp.abs(wrap_angle(target_yaw - rpy[:, 2])) < 0.05)
        exits = jnp.stack(
            [
                all_(err < 0.006) & yaw_ok,
                all_(err < 0.004),
                ((es.timer >= 3) & all_(grip >= GRIP_CONFIRM)) | (es.timer >= CLOSE_TIMEOUT),
                all_(jnp.abs(pos[:, 2] - LIFT_Z) < 0.01),
                jnp.zeros((), bool),
            ]
        )
        grips = jnp.array([1.0, 1.0, 0.0, 0.0, 0.0])
        speeds = jnp.array([0.04, 0.015, 0.0, 0.015, 0.01])
        idle = jnp.zeros(7).at[6].set(1.0)  # an inactive arm stays put, open
        action = jnp.concatenate(
            [
                move_action(
                    pos[i], rpy[i], target[i], jnp.array([0.0, 0.0, target_yaw]),
                    select(es.phase, grips), select(es.phase, speeds),
                )
                if i in active_arms else idle
                for i in range(len(arms))
            ]
        )
        memory = es.memory.at[0].set(target_yaw)
        return action, advance(es, select(es.phase, exits), memory)

    return Expert(act=act, num_phases=len(names), phase_names=names)
