"""Scripted expert for ``lift_fragile``: a tactile force rule sets the grip before lifting."""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from mla_jax.sim.env import RigEnv, SimState
from mla_jax.sim.experts.base import (Expert, ExpertState, advance, blind_rule, initial_expert_state, move_action,
                                      pinched, select, tcp, weaker_pad, wrap_angle, wrap_quarter)
from mla_jax.sim.scene import FINGER_RANGE
from mla_jax.sim.tasks import lift_fragile as task_mod
from mla_jax.sim.tasks._common import body_yaw

GRIP_TARGET = 3.5  # newtons: firm enough to lift 80 g with friction 1.5, half the break force
GRIP_RAMP = 0.025  # gripper command closed per control step while squeezing (1 mm of finger travel)
RAISED = 0.005  # metres above its resting height: a box held this high is already being lifted

# lift_fragile_hidden: squeeze in small steps from first contact and stop when the wall gives (the
# force on the wall's pad, the weaker one, stops rising as it did), then open to HOLD_FRACTION of
# the force it gave at. The weaker pad: once the wall gives, the box slides towards it on the table
# and the other pad adds the table's friction to the wall's force.
CONTACT_FORCE = 0.2  # newtons: the pads touch the box
YIELD_RAMP = 0.35e-3 / FINGER_RANGE  # gripper command per step after contact (0.35 mm of closing)
# newtons of pad force per unit of gripper command on a box wall that holds: 0.36 N per mm closed
# (MuJoCo C, the box pinched at the home posture; MJX on the table: 0.345)
GRIP_SLOPE = 0.36e3 * FINGER_RANGE
# the wall gives when two steps running (from the third step after contact) raise the force by
# less than this fraction of what the slope gives
YIELD_RISE = 0.5
HOLD_FRACTION = 0.8
# The touch-blind twin closes, at the same rates, to the command that holds the nominal box (the
# crush range's geometric mean) at HOLD_FRACTION of its strength, from where the pads meet the box
# (CONTACT_COMMAND: the command the pad force extrapolates to zero at, MJX on the table): the grip
# the touch expert ends with on that box.
CONTACT_COMMAND = 0.465
NOMINAL_CRUSH = float(np.sqrt(task_mod.HIDDEN_CRUSH_FORCE[0] * task_mod.HIDDEN_CRUSH_FORCE[1]))
BLIND_GRIP = CONTACT_COMMAND - HOLD_FRACTION * NOMINAL_CRUSH / GRIP_SLOPE


def make_expert(env: RigEnv, *, blind: bool | str = False) -> Expert:
    """Descend around the box, close the gripper step by step until the tactile normal force
    reaches ``GRIP_TARGET`` (a force rule on the pads' readings), hold that command, lift.

    On ``lift_fragile_hidden`` the squeeze goes on in ``YIELD_RAMP`` steps from first contact until
    the wall gives (the force rose by under ``YIELD_RISE`` of what a holding wall gives), then
    opens to the command that presses ``HOLD_FRACTION`` of the force it gave at; ``blind`` (that
    task only, any rule): close at the same rates to ``BLIND_GRIP``, whatever the pads feel."""
    hidden = bool(getattr(env.task, "hidden_physics", False))
    rule = blind_rule(blind)
    if rule is not None and not hidden:
        raise ValueError(f"{env.task.name}: the touch-blind expert needs the hidden box (lift_fragile_hidden)")
    names = ("above", "descend", "squeeze", "settle", "lift", "done")
    arm = env.scene.arms[0]
    body = env.scene.object_body_ids["fragile"]
    # Start squeezing a few millimetres outside the box faces.
    g_start = min(1.0, (task_mod.OBJECT_HALF[0] + 0.004) / FINGER_RANGE)

    def hidden_squeeze(es, wall_force, g_mem):
        """(next command, exit, memory[2:6]). memory: [2] the last force on the wall's pad, [3] the
        command the rigid wall's force extrapolates to zero at (0 before contact), [4] the steps
        running whose rise was low, [5] the steps since contact."""
        prev, contact_g, streak, since = es.memory[2], es.memory[3], es.memory[4], es.memory[5]
        touched = contact_g > 0.0
        first = ~touched & (wall_force >= CONTACT_FORCE)
        since = since + touched.astype(jnp.float32)
        if rule is not None:
            # the same rates, switched where the pads meet the box's faces, not where they feel them
            g_next = jnp.where(g_mem > CONTACT_COMMAND + YIELD_RAMP, g_mem - GRIP_RAMP, g_mem - YIELD_RAMP)
            done = g_next <= BLIND_GRIP
            return jnp.maximum(g_next, BLIND_GRIP), done, jnp.stack([wall_force, contact_g, streak, since])
        low = touched & (since >= 3) & (wall_force > 0.4) & (wall_force - prev < YIELD_RISE * GRIP_SLOPE * YIELD_RAMP)
        streak = jnp.where(low, streak + 1.0, 0.0)
        gave = streak >= 2
        # re-estimated on every step the wall holds (the larger the force, the better the estimate)
        contact_g = jnp.where((first | touched) & ~low, g_mem + wall_force / GRIP_SLOPE, contact_g)
        hold = contact_g - HOLD_FRACTION * wall_force / GRIP_SLOPE
        g_next = jnp.where(gave, hold, jnp.where(touched | first, g_mem - YIELD_RAMP, g_mem - GRIP_RAMP))
        done = gave | (g_next <= 0.0)
        return jnp.maximum(g_next, 0.0), done, jnp.stack([wall_force, contact_g, streak, since])

    def act(es: ExpertState, sim: SimState):
        d = sim.data
        pos, rpy = tcp(sim, arm)
        obj = d.xpos[body]
        yaw = wrap_quarter(body_yaw(d, body))
        grip_force = jnp.maximum(sim.tactile[0, 0], sim.tactile[0, 6])
        g_mem = jnp.where(es.phase < 2, g_start, es.memory[1])
        squeezing = es.phase == 2
        if hidden:
            g_sq, squeezed, mem_sq = hidden_squeeze(es, weaker_pad(sim), g_mem)
            g_next = jnp.where(squeezing, g_sq, g_mem)
        else:
            g_next = jnp.where(squeezing & (grip_force < GRIP_TARGET), g_mem - GRIP_RAMP, g_mem)
            squeezed = (grip_force >= GRIP_TARGET) | (g_next <= 0.0)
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
                squeezed,
                es.timer >= 4,
                jnp.abs(pos[2] - lift_z) < 0.01,
                jnp.zeros((), bool),
            ]
        )
        action = move_action(
            pos, rpy, target, jnp.array([0.0, 0.0, target_yaw]), select(es.phase, grips), select(es.phase, speeds)
        )
        memory = es.memory.at[0].set(target_yaw).at[1].set(jnp.where(squeezing, g_next, g_mem))
        if hidden:
            memory = memory.at[2:6].set(jnp.where(squeezing, mem_sq, es.memory[2:6]))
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
