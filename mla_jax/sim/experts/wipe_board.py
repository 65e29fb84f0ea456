"""Scripted expert for ``wipe_board``: grasp the eraser, press it on the row of cells with a force
rule, wipe along the row (back and forth until every cell is clear), lift it off."""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from mla_jax.sim.env import RigEnv, SimState
from mla_jax.sim.experts.base import (Expert, ExpertState, advance, blind_rule, felt_press, move_action, select, tcp,
                                      wrap_angle, wrap_half)
from mla_jax.sim.tasks import wipe_board as task_mod
from mla_jax.sim.tasks._common import body_yaw

CARRY_Z = 0.13  # tcp height while carrying (metres)
# Newtons: the proportional rule below settles under its target (the hand gives way a little under
# load each step: 5.24 +- 0.03 N while wiping, over keys 0..99), so aim above the middle of the band.
FORCE_TARGET = 0.5 * (task_mod.FORCE_LOW + task_mod.FORCE_HIGH) + 0.5
FORCE_GAIN = 0.7 / task_mod.FELT_STIFFNESS  # metres of tcp height per newton of force error
PASS_END = task_mod.CELL_CENTRES[-1] + task_mod.CELL_HALF + 0.01  # board-frame |u| where a pass turns
WIPE_SPEED = 0.008  # metres per control step along the row
PRESS_STEP = 0.003  # metres per control step while pressing (about 1.8 N of felt spring)

# wipe_board_hidden: the felt's stiffness is one of 8x (``HIDDEN_FELT_STIFFNESS``), so the force
# rule's gain is set for the geometric-mean felt (``NOMINAL_STIFFNESS``) at a fraction that keeps
# the loop stable on the stiffest (gain x stiffness 1.13 there, 0.14 on the softest).
NOMINAL_STIFFNESS = float(np.sqrt(task_mod.HIDDEN_FELT_STIFFNESS[0] * task_mod.HIDDEN_FELT_STIFFNESS[1]))
HIDDEN_GAIN = 0.4 / NOMINAL_STIFFNESS
HIDDEN_WIPE_FORCE = 0.5 * sum(task_mod.HIDDEN_FORCE_BAND)  # newtons: the band's middle
# The rule's target. On the commanded reference (the task's) the rule integrates, so it holds its
# target: the band's middle. On the measured reference the hand's give under load left the force
# under the target (4.4-4.7 N held for 6.3 N over 16 keys of 300-2250 N/m, the stiffer felts
# lower), so it aimed 1.3 N higher.
MEASURED_TARGET_OFFSET = 1.3
FELT_WEIGHT = task_mod.FELT_MASS * 9.81  # newtons the felt adds to its spring's force on the board
# The touch-blind expert presses the felt to the compression that gives HIDDEN_WIPE_FORCE on the
# nominal felt and holds that height (from the exact poses of the board and the eraser). On the
# commanded reference its height rule integrates and reaches that depth (4.9-5.3 mm held with the
# sag below added, over 12 keys); on the measured one it settled short under load, by ~0.8 mm
# (3.3-3.5 mm held for 4.25 mm asked, over 16 keys), which its aim there included, and its press
# phase ended at the phase's 30-step timeout rather than on reaching the depth.
BLIND_SAG = 0.0008  # metres, the measured reference only
BLIND_COMPRESSION = (HIDDEN_WIPE_FORCE - task_mod.FELT_PRELOAD - FELT_WEIGHT) / NOMINAL_STIFFNESS
# The offset twin (``blind="offset"``) presses by command instead: it lowers at PRESS_STEP until the
# felt is seen on the board, then steps OFFSET_DZ down for OFFSET_PRESS_STEPS steps on the board
# and wipes holding that command. The press is set, by trial over 12 keys, to hold about the band's
# middle on the nominal felt: 7 mm of command compressed every felt by 3.5-5.6 mm and held 5 N at
# about 950 N/m (the nominal is 849); 11.5 mm (what the touch expert adds after first contact on
# the nominal felt, at 6 N) compressed them by ~9 mm and held 5 N at ~420 N/m.
OFFSET_DZ = 0.0007
OFFSET_PRESS_STEPS = 10
# On the measured reference (the task's before its lip and commanded reference) a steady step was
# a force command, so this twin stepped down throughout, by the step the touch rule settled at
# while wiping (HIDDEN_GAIN x (target - the 4.55 N it held)): it wiped 100 of 100 episodes.
MEASURED_OFFSET_DZ = HIDDEN_GAIN * (HIDDEN_WIPE_FORCE + MEASURED_TARGET_OFFSET - 4.55)
MEASURED_OFFSET_PRESS_STEPS = 15


def make_expert(env: RigEnv, *, blind: bool | str = False) -> Expert:
    """Grasp the eraser's handle from above, carry it to the start of the row with the felt's
    long axis along the row, lower it to just above the board, press down in small steps until
    the felt force is inside the band, then wipe along the row at constant speed while a proportional
    force rule (privileged felt/board force from ``info``; on ``wipe_board_hidden`` the pads'
    shear) moves the hand up or down to hold the middle of the band; turn at each end of the row
    until every cell is cleared; lift.

    On ``wipe_board_hidden`` the press steps and the rule's gain are set for the range of felt
    stiffnesses (``HIDDEN_GAIN``). ``blind`` (that task only): a touch-blind variant, whose
    force decisions are replaced by the nominal felt's: ``"depth"`` (or True) presses to
    ``BLIND_COMPRESSION`` and holds that height while wiping, ``"offset"`` steps ``OFFSET_DZ``
    down for ``OFFSET_PRESS_STEPS`` steps from first contact and then holds that command while
    wiping, whatever the force (on the measured reference: steps down throughout)."""
    hidden = bool(getattr(env.task, "hidden_physics", False))
    rule = blind_rule(blind)
    if rule is not None and not hidden:
        raise ValueError(f"{env.task.name}: the touch-blind expert needs the hidden-stiffness felt (wipe_board_hidden)")
    low = env.task.force_band[0]
    # newtons: the eraser hangs from the pads by its weight; pressing takes that off them
    eraser_weight = float(env.mj_model.body_subtreemass[env.scene.object_body_ids["eraser"]]) * 9.81
    commanded = env.action_reference == "command"
    hidden_target = HIDDEN_WIPE_FORCE + (0.0 if commanded else MEASURED_TARGET_OFFSET)
    force_target, gain = (hidden_target, HIDDEN_GAIN) if hidden else (FORCE_TARGET, FORCE_GAIN)
    blind_compression = BLIND_COMPRESSION + (0.0 if commanded else BLIND_SAG)
    offset_dz, offset_steps = (OFFSET_DZ, OFFSET_PRESS_STEPS) if commanded else (MEASURED_OFFSET_DZ,
                                                                                  MEASURED_OFFSET_PRESS_STEPS)
    names = ("above", "descend", "close", "lift", "transfer", "lower", "press", "wipe", "lift_off", "done")
    task = env.task
    arm = env.scene.arms[0]
    eraser_id = env.scene.object_body_ids["eraser"]
    open_, closed = 1.0, 0.0

    def act(es: ExpertState, sim: SimState):
        d = sim.data
        pos, rpy = tcp(sim, arm)
        eraser = d.xpos[eraser_id]
        grasp = eraser + d.xmat[eraser_id].reshape(3, 3)[:, 2] * task_mod.GRASP_HEIGHT
        eraser_yaw = body_yaw(d, eraser_id)
        felt_xy = task.felt_xy(d)
        felt_z = d.xpos[task.ids["felt_body"], 2]
        centre, board_yaw = task.board_frame(d)
        axis = jnp.stack([jnp.cos(board_yaw), jnp.sin(board_yaw)])
        # hidden: the press force as touch reads it (the felt/board contact is frictionless, so the
        # pads carry all of the felt's push); within 0.02 N of the felt/board force while wiping
        force = felt_press(sim, eraser_weight) if hidden else sim.info["press_force"]
        cleared = jnp.all(sim.info["cleared"])
        # Pass direction along the row (+1 / -1), kept in memory[1]; the first pass runs +u.
        direction = jnp.where(es.memory[1] == 0.0, 1.0, es.memory[1])
        u = jnp.dot(felt_xy - centre, axis)
        turn = (es.phase == 7) & (direction * u >= PASS_END - 0.004)
        direction = jnp.where(turn, -direction, direction)

        offset = pos[:2] - felt_xy  # felt's place in the hand, once held
        start_xy = centre - axis * PASS_END + offset
        end_xy = centre + direction * axis * PASS_END + offset
        lower_z = pos[2] - (felt_z - task.board_top(d) - 0.008)  # felt 8 mm above the board
        if rule == "offset":  # down by command from the felt's first contact seen on the board
            on_board = felt_z <= task.board_top(d) + 0.0005
            dz = 0.0 if commanded else -offset_dz  # commanded: hold the pressed command while wiping
            press_dz = jnp.where(on_board, -offset_dz, -PRESS_STEP)
            # commanded: count the steps on the board (memory[2]); measured: the press phase's steps
            pressed = (es.memory[2] if commanded else es.timer) >= offset_steps
        elif rule == "depth":  # hold the felt at the nominal compression: the eraser's origin under the board's top
            depth_error = task.board_top(d) - blind_compression - eraser[2]
            dz = jnp.clip(depth_error, -0.004, 0.004)
            press_dz = jnp.clip(depth_error, -PRESS_STEP, PRESS_STEP)
            pressed = jnp.abs(depth_error) < 0.0005
        else:
            # Force rule: too much force -> raise the hand, too little -> lower it.
            dz = jnp.clip(gain * (force - force_target), -0.004, 0.004)
            # hidden: steps that shrink as the force nears its target (a stiff felt gains 7 N in 3 mm)
            press_dz = (jnp.where(force < 0.5, -PRESS_STEP, -jnp.clip(gain * (force_target - force), 0.0005, PRESS_STEP))
                        if hidden else -PRESS_STEP)
            pressed = force >= low + 0.5
        wipe_dxy = end_xy - pos[:2]
        wipe_dxy = wipe_dxy * jnp.minimum(1.0, WIPE_SPEED / jnp.maximum(jnp.linalg.norm(wipe_dxy), 1e-9))
        hold = pos
        targets = jnp.stack(
            [
                grasp + jnp.array([0.0, 0.0, 0.10]),
                grasp,
                hold,
                jnp.array([pos[0], pos[1], CARRY_Z]),
                jnp.array([start_xy[0], start_xy[1], CARRY_Z]),
                jnp.array([start_xy[0], start_xy[1], lower_z]),
                jnp.array([start_xy[0], start_xy[1], pos[2] + press_dz]),
                jnp.array([pos[0] + wipe_dxy[0], pos[1] + wipe_dxy[1], pos[2] + dz]),
                jnp.array([pos[0], pos[1], CARRY_Z]),
                hold,
            ]
        )
        grips = jnp.array([open_, open_, closed, closed, closed, closed, closed, closed, closed, closed])
        speeds = jnp.array([0.04, 0.015, 0.0, 0.02, 0.03, 0.015, 0.05, 0.05, 0.02, 0.0])
        target = select(es.phase, targets)
        err = jnp.linalg.norm(target - pos)
        # Approach: align with the handle; carrying: turn the felt's long axis along the row.
        grasp_yaw = wrap_half(eraser_yaw)
        row_yaw = rpy[2] + wrap_half(board_yaw - eraser_yaw)
        target_yaw = jnp.where(es.phase <= 1, grasp_yaw, jnp.where(es.phase <= 3, es.memory[0], row_yaw))
        yaw_ok = jnp.abs(wrap_angle(target_yaw - rpy[2])) < 0.05
        exits = jnp.stack(
            [
                (err < 0.01) & yaw_ok,
                err < 0.004,
                es.timer >= 6,
                jnp.abs(pos[2] - CARRY_Z) < 0.01,
                (err < 0.006) & yaw_ok,
                err < 0.004,
                pressed | (es.timer >= 30),
                cleared,
                jnp.abs(pos[2] - CARRY_Z) < 0.01,
                jnp.zeros((), bool),
            ]
        )
        action = move_action(
            pos, rpy, target, jnp.array([0.0, 0.0, target_yaw]), select(es.phase, grips), select(es.phase, speeds)
        )
        memory = es.memory.at[0].set(jnp.where(es.phase <= 1, grasp_yaw, es.memory[0])).at[1].set(direction)
        if rule == "offset":
            memory = memory.at[2].add(((es.phase == 6) & on_board).astype(jnp.float32))
        return action, advance(es, select(es.phase, exits), memory)

    return Expert(act=act, num_phases=len(names), phase_names=names)
