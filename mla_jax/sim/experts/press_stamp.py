"""Scripted expert for ``press_stamp``: grasp, carry, press until the force event, lift off."""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from mla_jax.sim.env import RigEnv, SimState
from mla_jax.sim.experts.base import (Expert, ExpertState, advance, blind_rule, felt_press, initial_expert_state,
                                      move_action, pinched, select, tcp, weaker_pad, wrap_angle, wrap_half)
from mla_jax.sim.tasks import press_stamp as task_mod
from mla_jax.sim.tasks._common import body_yaw

CARRY_Z = 0.17  # tcp height while carrying (metres)
HELD_HEIGHT = 0.01  # the stamp's origin this far above the table (metres): it is off the table
# 'close' ends once both pads read GRIP_FORCE (the closed gripper squeezes the handle with ~6 N
# within two or three steps) and at least CLOSE_MIN_STEPS have passed, or after CLOSE_MAX_STEPS
# (a grasp that closed on nothing is lifted too). A fixed 9-step close held the hand still for
# ~6 steps after the grip had settled: every frame of that pause looks the same, so the policies
# trained on it could not tell when to lift: 19-32 of 50 never lifted it, holding the gripped handle still.
GRIP_FORCE = 4.0  # newtons on each pad
CLOSE_MIN_STEPS, CLOSE_MAX_STEPS = 2, 8

# press_stamp_hidden: the spring's stiffness is one of 8x (``HIDDEN_SPRING_STIFFNESS``). The touch
# expert presses in steps that shrink as the force read from its pads nears PRESS_TARGET, with
# the gain set for the geometric-mean spring at a fraction that cannot overshoot the smudge
# limit on the stiffest, and stops once the reading passes the threshold by PRESS_MARGIN.
NOMINAL_STIFFNESS = float(np.sqrt(task_mod.HIDDEN_SPRING_STIFFNESS[0] * task_mod.HIDDEN_SPRING_STIFFNESS[1]))
PRESS_TARGET = 0.5 * sum(task_mod.HIDDEN_PRESS_BAND)  # newtons
PRESS_GAIN = 0.4 / NOMINAL_STIFFNESS  # metres of hand travel per newton short of the target
PRESS_MARGIN = 0.7  # newtons over the threshold the pads' reading must show
# metres per control step once the face touches: at least MIN_PRESS_STEP, so the press outruns
# the handle's creep in the grip (a 0.5 mm step stalled on a stiff spring as the handle slid)
MIN_PRESS_STEP, MAX_PRESS_STEP = 0.001, 0.002
FACE_WEIGHT = 0.04 * 9.81  # newtons the face adds to its spring's force on the paper
# The touch-blind expert presses the face to the compression that gives PRESS_TARGET on the
# nominal spring (from the exact poses of the paper and the stamp) and lifts once it is there
# (within BLIND_REACHED, at least BLIND_HOLD steps into the press) or after BLIND_TIMEOUT steps
# (a stiff spring holds the hand off its target); its height rule settles
# short under load, by ~1.1 mm (5.2-5.5 mm held for 6.5 mm asked), which BLIND_SAG adds
BLIND_SAG = 0.0012
BLIND_COMPRESSION = (PRESS_TARGET - task_mod.SPRING_PRELOAD - FACE_WEIGHT) / NOMINAL_STIFFNESS + BLIND_SAG
BLIND_REACHED = 0.0015
BLIND_HOLD = 3
BLIND_TIMEOUT = 15
BLIND_CLOSE_STEPS = 3
# The offset twin (``blind="offset"``) presses by command instead: it lowers at MAX_PRESS_STEP until
# the face is seen on the paper, then steps OFFSET_STEP for the rest of OFFSET_STEPS press-phase
# steps (enough for the softest spring's 10 mm) and lifts. With actions on the measured pose a held
# step loads the press with about the arm's servo stiffness times it, whatever the spring (the
# touch expert's steps end at 1-2 mm too): it pressed 97 / 100. On the commanded pose, the task's
# reference (mla_jax.sim.control), the load grows with the spring's stiffness times the travel.
OFFSET_STEP = 0.0015
OFFSET_STEPS = 20


def make_expert(env: RigEnv, *, blind: bool | str = False) -> Expert:
    """Grasp the stamp's handle from above, carry it over the paper, lower it, press with a
    ramped downward command until the task's press event fires, lift it off.

    On ``press_stamp_hidden`` the press is read from the pads (the stamp's weight less their
    shear along the fingertips) and stepped as above; ``blind`` (that task only): a touch-blind
    variant, ``"depth"`` (or True) pressing to ``BLIND_COMPRESSION`` whatever the force, ``"offset"``
    stepping ``OFFSET_STEP`` down for a fixed count of steps."""
    hidden = bool(getattr(env.task, "hidden_physics", False))
    rule = blind_rule(blind)
    if rule is not None and not hidden:
        raise ValueError(f"{env.task.name}: the touch-blind expert needs the hidden spring (press_stamp_hidden)")
    names = ("above", "descend", "close", "lift", "transfer", "lower", "press", "lift_off", "done")
    arm = env.scene.arms[0]
    stamp_id = env.scene.object_body_ids["stamp"]
    paper_id = env.scene.object_body_ids["paper"]
    open_, closed = 1.0, 0.0
    stamp_weight = float(env.mj_model.body_subtreemass[stamp_id]) * 9.81

    def act(es: ExpertState, sim: SimState):
        d = sim.data
        pos, rpy = tcp(sim, arm)
        stamp = d.xpos[stamp_id]
        grasp = stamp + d.xmat[stamp_id].reshape(3, 3)[:, 2] * task_mod.GRASP_HEIGHT
        yaw = wrap_half(body_yaw(d, stamp_id))
        # the touch-blind twin closes for the steps the touch expert's grip takes to settle
        if rule is not None:
            gripped = es.timer >= BLIND_CLOSE_STEPS
        else:
            gripped = weaker_pad(sim) >= GRIP_FORCE
        paper = d.xpos[paper_id]
        paper_top = paper[2] + task_mod.PAPER_HALF[2]
        offset = pos - stamp  # stamp's place in the hand, once held
        over_paper = jnp.array([paper[0] + offset[0], paper[1] + offset[1], CARRY_Z])
        lower_z = pos[2] - (stamp[2] - paper_top - 0.01)
        if rule == "offset":  # down by command once the face is seen on the paper, for a fixed time
            on_paper = stamp[2] <= paper_top + 0.0005
            press_z = pos[2] - jnp.where(on_paper, OFFSET_STEP, MAX_PRESS_STEP)
            pressed = es.timer >= OFFSET_STEPS
        elif rule == "depth":  # the face at the nominal compression: the stamp's origin under the paper's top
            depth_error = paper_top - BLIND_COMPRESSION - stamp[2]
            press_z = pos[2] + jnp.clip(depth_error, -MAX_PRESS_STEP, MAX_PRESS_STEP)
            pressed = ((jnp.abs(depth_error) < BLIND_REACHED) & (es.timer >= BLIND_HOLD)) | (es.timer >= BLIND_TIMEOUT)
        elif hidden:
            force = felt_press(sim, stamp_weight)  # what the pads feel of the press
            step = jnp.where(force < 0.5, MAX_PRESS_STEP,  # no more before contact: 2 mm on the stiffest spring is 5.4 N
                             jnp.clip(PRESS_GAIN * (PRESS_TARGET - force), MIN_PRESS_STEP, MAX_PRESS_STEP))
            press_z = pos[2] - step
            pressed = force >= task_mod.HIDDEN_PRESS_BAND[0] + PRESS_MARGIN
        else:
            # a ramp until the press event; a steeper one (2 mm + 0.5 mm a step) twisted a stamp
            # held off its handle's centre out of the grip (bench/bench_grasp_tolerance.py)
            press_z = pos[2] - (0.001 + 0.0003 * es.timer.astype(jnp.float32))
            pressed = sim.info["pressed"]
        hold = pos
        targets = jnp.stack(
            [
                grasp + jnp.array([0.0, 0.0, 0.10]),
                grasp,
                hold,
                jnp.array([pos[0], pos[1], CARRY_Z]),
                over_paper,
                jnp.array([over_paper[0], over_paper[1], lower_z]),
                jnp.array([over_paper[0], over_paper[1], press_z]),
                jnp.array([pos[0], pos[1], CARRY_Z]),
                hold,
            ]
        )
        grips = jnp.array([open_, open_, closed, closed, closed, closed, closed, closed, closed])
        speeds = jnp.array([0.03, 0.012, 0.0, 0.012, 0.02, 0.012, 0.05, 0.015, 0.0])
        target = select(es.phase, targets)
        err = jnp.linalg.norm(target - pos)
        # The heading is set while approaching and then kept: the held stamp turns with the hand.
        target_yaw = jnp.where(es.phase <= 1, yaw, es.memory[0])
        yaw_ok = jnp.abs(wrap_angle(target_yaw - rpy[2])) < 0.05
        exits = jnp.stack(
            [
                (err < 0.01) & yaw_ok,
                err < 0.004,
                (gripped & (es.timer >= CLOSE_MIN_STEPS)) | (es.timer >= CLOSE_MAX_STEPS),
                jnp.abs(pos[2] - CARRY_Z) < 0.01,
                err < 0.006,
                err < 0.004,
                pressed | (es.timer >= 40),
                jnp.abs(pos[2] - CARRY_Z) < 0.01,
                jnp.zeros((), bool),
            ]
        )
        action = move_action(
            pos, rpy, target, jnp.array([0.0, 0.0, target_yaw]), select(es.phase, grips), select(es.phase, speeds)
        )
        memory = es.memory.at[0].set(jnp.where(es.phase <= 1, yaw, es.memory[0]))
        return action, advance(es, select(es.phase, exits), memory)

    def resume(sim: SimState) -> ExpertState:
        """A stamp pinched at its handle is kept at the hand's heading: lifted off the table it is
        carried on ('lift'), pressed it is lifted off ('lift_off'), still on the table the grip
        is held and then lifted ('close'); anything else starts the grasp again from 'above'
        (which opens the hand). Releasing a good grasp would teach a policy to let go where
        the demonstrations hold on."""
        d = sim.data
        _, rpy = tcp(sim, arm)
        stamp = d.xpos[stamp_id]
        grasp = stamp + d.xmat[stamp_id].reshape(3, 3)[:, 2] * task_mod.GRASP_HEIGHT
        held = pinched(sim, arm, grasp)  # the handle's grasp point between the pads
        held_phase = jnp.where(sim.info["pressed"], names.index("lift_off"),
                               jnp.where(stamp[2] > HELD_HEIGHT, names.index("lift"), names.index("close")))
        start = initial_expert_state()
        return ExpertState(phase=jnp.where(held, held_phase, 0).astype(jnp.int32), timer=start.timer,
                           memory=start.memory.at[0].set(jnp.where(held, rpy[2], 0.0)))

    return Expert(act=act, num_phases=len(names), phase_names=names, resume=resume)
