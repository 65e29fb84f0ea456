"""Scripted expert for ``lift_fragile``: a tactile force rule sets the grip before lifting."""
from __future__ import annotations

import jax.numpy as jnp

from mla_jax.sim.env import RigEnv, SimState
from mla_jax.sim.experts.base import (Expert, ExpertState, advance, initial_expert_state, move_action, pinched, select,
                                      tcp, wrap_angle, wrap_quarter)
from mla_jax.sim.scene import FINGER_RANGE
from mla_jax.sim.tasks import lift_fragile as task_mod
from mla_jax.sim.tasks._common import body_yaw

GRIP_TARGET = 3.5  # newtons: firm enough to lift 80 g with friction 1.5, half the break force
GRIP_RAMP = 0.025  # gripper command closed per control step while squeezing (1 mm of finger travel)
RAISED = 0.005  # metres above its resting height: a box held this high is already being lifted


def make_expert(env: RigEnv) -> Expert:
    """Descend around the box, close the gripper step by step until the tactile normal force
    reaches ``GRIP_TARGET`` (a force rule on the pads' readings), hold that command, lift."""
    names = ("above", "descend", "squeeze", "settle", "lift", "done")
    arm = env.scene.arms[0]
    body = env.scene.object_body_ids["fragile"]
    # Start squeezing a few millimetres outside the box faces.
    g_start = min(1.0, (task_mod.OBJECT_HALF[0] + 0.004) / FINGER_RANGE)

    def act(es: ExpertState, sim: SimState):
        d = sim.data
        pos, rpy = tcp(sim, arm)
        obj = d.xpos[body]
        yaw = wrap_quarter(body_yaw(d, body))
        grip_force = jnp.maximum(sim.tactile[0, 0], sim.tactile[0, 6])
        g_mem = jnp.where(es.phase < 2, g_start, es.memory[1])
        squeezing = es.phase == 2
        g_next = jnp.where(squeezing & (grip_force < GRIP_TARGET), g_mem - GRIP_RAMP, g_mem)
        lift_z = task_mod.OBJECT_HALF[2] + task_mod.LIFT_HEIGHT + 0.05
        targets = jnp.stack(
            [obj + jnp.array([0.0, 0.0, 0.10]), obj, pos, pos, jnp.array([pos[0], pos[1], lift_z]), pos]
        )
        grips = jnp.stack([1.0, 1.0, g_next, g_mem, g_mem, g_mem])
        speeds = jnp.array([0.03, 0.012, 0.0, 0.0, 0.012, 0.0])
        target = select(es.phase, targets)
        err = jnp.linalg.norm(target - pos)
        target_yaw = jnp.where(es.phase <= 1, yaw, es.memory[0])
        yaw_ok = jnp.abs(wrap_angle(target_yaw - rpy[2])) < 0.05
        exits = jnp.stack(
            [
                (err < 0.01) & yaw_ok,
                err < 0.004,
                (grip_force >= GRIP_TARGET) | (g_next <= 0.0),
                es.timer >= 4,
                jnp.abs(pos[2] - lift_z) < 0.01,
                jnp.zeros((), bool),
            ]
        )
        action = move_action(
            pos, rpy, target, jnp.array([0.0, 0.0, target_yaw]), select(es.phase, grips), select(es.phase, speeds)
        )
        memory = es.memory.at[0].set(target_yaw).at[1].set(jnp.where(squeezing, g_next, g_mem))
        return action, advance(es, select(es.phase, exits), memory)

    def resume(sim: SimState) -> ExpertState:
        """A box pinched between the pads is kept in the grip the hand holds it with. Raised off
        the table with the force rule met, it is lifted on at once ('lift'); otherwise 'squeeze'
        from the gripper's current command (it closes on until the force rule is met), then
        settle and lift. Anything else starts from 'above' (which opens the hand). Opening a
        good grip would teach a policy to let go where the demonstrations hold on, and a settle
        in mid-air would teach it to stop there: the pause looks the same from its first step to
        its last, so a policy that learns it cannot tell when to go on."""
        d = sim.data
        _, rpy = tcp(sim, arm)
        box = d.xpos[body]
        held = pinched(sim, arm, box)  # the box's centre between the pads
        grip_force = jnp.maximum(sim.tactile[0, 0], sim.tactile[0, 6])
        lifting = (box[2] > task_mod.OBJECT_HALF[2] + RAISED) & (grip_force >= GRIP_TARGET)
        command = d.ctrl[arm.gripper_actuator_id] / FINGER_RANGE  # the gripper command in [0, 1] last applied
        start = initial_expert_state()
        memory = start.memory.at[0].set(jnp.where(held, rpy[2], 0.0)).at[1].set(jnp.where(held, command, 0.0))
        phase = jnp.where(held, jnp.where(lifting, names.index("lift"), names.index("squeeze")), 0)
        return ExpertState(phase=phase.astype(jnp.int32), timer=start.timer, memory=memory)

    return Expert(act=act, num_phases=len(names), phase_names=names, resume=resume)
