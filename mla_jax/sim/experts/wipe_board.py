"""Scripted expert for ``wipe_board``: grasp the eraser, press it on the row of cells with a force
rule, wipe along the row (back and forth until every cell is clear), lift it off."""
from __future__ import annotations

import jax.numpy as jnp

from mla_jax.sim.env import RigEnv, SimState
from mla_jax.sim.experts.base import Expert, ExpertState, advance, move_action, select, tcp, wrap_angle, wrap_half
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


def make_expert(env: RigEnv) -> Expert:
    """Grasp the eraser's handle from above, carry it to the start of the row with the felt's
    long axis along the row, lower it to just above the board, press down in small steps until
    the felt force is inside the band, then wipe along the row at constant speed while a proportional
    force rule (privileged felt/board force from ``info``) moves the hand up or down to hold
    the middle of the band; turn at each end of the row until every cell is cleared; lift."""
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
        force = sim.info["press_force"]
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
        # Force rule: too much force -> raise the hand, too little -> lower it.
        dz = jnp.clip(FORCE_GAIN * (force - FORCE_TARGET), -0.004, 0.004)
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
                jnp.array([start_xy[0], start_xy[1], pos[2] - PRESS_STEP]),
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
                (force >= task_mod.FORCE_LOW + 0.5) | (es.timer >= 30),
                cleared,
                jnp.abs(pos[2] - CARRY_Z) < 0.01,
                jnp.zeros((), bool),
            ]
        )
        action = move_action(
            pos, rpy, target, jnp.array([0.0, 0.0, target_yaw]), select(es.phase, grips), select(es.phase, speeds)
        )
        memory = es.memory.at[0].set(jnp.where(es.phase <= 1, grasp_yaw, es.memory[0])).at[1].set(direction)
        return action, advance(es, select(es.phase, exits), memory)

    return Expert(act=act, num_phases=len(names), phase_names=names)
