"""Scripted expert for ``place_dish_rack``: pinch the rim, roll the plate upright, lower it into
the slot until the slot-bottom force event, release, retreat."""
from __future__ import annotations

import jax.numpy as jnp

from mla_jax.sim.env import RigEnv, SimState
from mla_jax.sim.experts.base import Expert, ExpertState, advance, move_action, select, tcp, wrap_angle, wrap_half
from mla_jax.sim.tasks import place_dish_rack as task_mod
from mla_jax.sim.tasks._common import body_yaw

LIFT_Z = 0.15  # tcp height before rolling the plate (its lowest point stays well above the table)
CLEARANCE = 0.025  # plate bottom above the wall tops while aligning over the slot
ROLL = jnp.pi / 2  # quarter turn about the gripper's closing axis
PRESS_DEPTH = 0.01  # the lowering target lies this far under the slot bottom; the force event stops it


def _away_from_zero(x, floor=0.3):
    """``x`` with its magnitude raised to at least ``floor`` (sign kept): a safe divisor."""
    return jnp.where(x < 0, -1.0, 1.0) * jnp.maximum(jnp.abs(x), floor)


def make_expert(env: RigEnv) -> Expert:
    """Top-down pinch of the rim, lift, roll a quarter turn so the board hangs vertical, carry
    it over the slot with the board's heading matched to the rack's and its tilt corrected
    (privileged plate pose), lower it until the board/slot-bottom force event, open, lift away."""
    names = ("above", "descend", "close", "lift", "roll", "align", "lower", "release", "retreat", "done")
    arm = env.scene.arms[0]
    plate_id = env.scene.object_body_ids["plate"]
    rack_id = env.scene.object_body_ids["rack"]
    grasp_local = jnp.asarray(task_mod.GRASP_POINT)
    open_, closed = 1.0, 0.0

    def act(es: ExpertState, sim: SimState):
        d = sim.data
        pos, rpy = tcp(sim, arm)
        plate = d.xpos[plate_id]
        prot = d.xmat[plate_id].reshape(3, 3)
        grasp = plate + prot @ grasp_local
        plate_yaw = body_yaw(d, plate_id)
        rack = d.xpos[rack_id]
        rrot = d.xmat[rack_id].reshape(3, 3)
        rack_yaw = body_yaw(d, rack_id)

        # Once held: the board's long axis (plate x) and face normal (plate z) in the world.
        px, pn = prot[:, 0], prot[:, 2]
        # Heading: turn the hand about world z so the board's x runs along the slot (either way).
        heading = jnp.arctan2(px[1], px[0])
        yaw_fix = wrap_half(rack_yaw - heading)
        # Tilt: a turn about the hand's closing axis (Euler roll) brings the normal horizontal.
        closing_axis = d.site_xmat[arm.tcp_site_id].reshape(3, 3)[:, 0]
        dn = jnp.cross(closing_axis, pn)[2]
        roll_fix = jnp.clip(-pn[2] / _away_from_zero(dn), -0.2, 0.2)
        # Sag: a turn about the board's normal (Euler pitch, for a rolled hand) levels its x axis.
        nw = jnp.array([-jnp.sin(rpy[2]), jnp.cos(rpy[2]), 0.0])
        dx = jnp.cross(nw, px)[2]
        pitch_fix = jnp.clip(-px[2] / _away_from_zero(dx), -0.2, 0.2)

        offset = pos - plate  # the board's centre relative to the hand, once held
        seat = rack + rrot @ jnp.array([0.0, 0.0, task_mod.BASE_TOP + task_mod.PLATE_HALF[1]])
        over = seat + jnp.array([0.0, 0.0, task_mod.WALL_TOP - task_mod.BASE_TOP + CLEARANCE]) + offset
        down = seat + offset - jnp.array([0.0, 0.0, PRESS_DEPTH])
        # Lowering slows down near the slot bottom, so the touch is a gentle force event.
        gap = plate[2] - seat[2]
        lower_speed = jnp.clip(0.3 * gap + 0.0015, 0.0015, 0.008)
        hold = pos
        up = jnp.array([pos[0], pos[1], LIFT_Z])
        targets = jnp.stack(
            [
                grasp + jnp.array([0.0, 0.0, 0.10]),
                grasp,
                hold,
                up,
                up,
                over,
                down,
                hold,
                es.memory[1:4],
                hold,
            ]
        )
        grips = jnp.array([open_, open_, closed, closed, closed, closed, closed, open_, open_, open_])
        speeds = jnp.stack([0.04, 0.012, 0.0, 0.02, 0.02, 0.025, lower_speed, 0.0, 0.02, 0.0])
        target = select(es.phase, targets)
        err = jnp.linalg.norm(target - pos)

        # Orientation per phase: top-down at the rim's heading, then the quarter roll, then the
        # corrections on the held plate; once released the hand keeps its orientation.
        yaw_kept = es.memory[0]
        flat = jnp.array([0.0, 0.0, yaw_kept])
        corrected = rpy + jnp.array([roll_fix, pitch_fix, yaw_fix])
        rpys = jnp.stack(
            [
                jnp.array([0.0, 0.0, plate_yaw]),
                jnp.array([0.0, 0.0, plate_yaw]),
                flat,
                flat,
                jnp.array([ROLL, 0.0, yaw_kept]),
                corrected,
                corrected,
                rpy,
                rpy,
                rpy,
            ]
        )
        target_rpy = select(es.phase, rpys)
        rot_err = jnp.max(jnp.abs(wrap_angle(target_rpy - rpy)))
        aligned = (jnp.abs(pn[2]) < 0.03) & (jnp.abs(yaw_fix) < 0.03)
        exits = jnp.stack(
            [
                (err < 0.01) & (rot_err < 0.05),
                err < 0.004,
                es.timer >= 6,
                jnp.abs(pos[2] - LIFT_Z) < 0.01,
                rot_err < 0.03,
                (err < 0.005) & aligned,
                (sim.info["bottom_force"] > task_mod.TOUCH_FORCE) | (es.timer >= 40),
                es.timer >= 4,
                es.timer >= 6,
                jnp.zeros((), bool),
            ]
        )
        # Rotation steps: quick while rolling, gentle while correcting.
        max_rot = jnp.where(es.phase == 4, 0.2, 0.1)
        action = move_action(pos, rpy, target, target_rpy, select(es.phase, grips), select(es.phase, speeds), max_rot)
        memory = es.memory.at[0].set(jnp.where(es.phase <= 1, plate_yaw, es.memory[0]))
        # Retreat: straight up from where the release left the hand.
        memory = memory.at[1:4].set(jnp.where(es.phase == 7, pos + jnp.array([0.0, 0.0, 0.08]), es.memory[1:4]))
        return action, advance(es, select(es.phase, exits), memory)

    return Expert(act=act, num_phases=len(names), phase_names=names)
