"""Scripted expert for ``press_stamp``: grasp, carry, press until the force event, lift off."""
from __future__ import annotations

import jax.numpy as jnp

from mla_jax.sim.env import RigEnv, SimState
from mla_jax.sim.experts.base import (Expert, ExpertState, advance, initial_expert_state, move_action, pinched, select,
                                      tcp, wrap_angle, wrap_half)
from mla_jax.sim.tasks import press_stamp as task_mod
from mla_jax.sim.tasks._common import body_yaw

CARRY_Z = 0.17  # tcp height while carrying (metres)
HELD_HEIGHT = 0.01  # the stamp's origin this far above the table (metres): it is off the table


def make_expert(env: RigEnv) -> Expert:
    """Grasp the stamp's handle from above, carry it over the paper, lower it, press with a
    ramped downward command until the task's press event fires, lift it off."""
    names = ("above", "descend", "close", "lift", "transfer", "lower", "press", "lift_off", "done")
    arm = env.scene.arms[0]
    stamp_id = env.scene.object_body_ids["stamp"]
    paper_id = env.scene.object_body_ids["paper"]
    open_, closed = 1.0, 0.0

    def act(es: ExpertState, sim: SimState):
        d = sim.data
        pos, rpy = tcp(sim, arm)
        stamp = d.xpos[stamp_id]
        grasp = stamp + d.xmat[stamp_id].reshape(3, 3)[:, 2] * task_mod.GRASP_HEIGHT
        yaw = wrap_half(body_yaw(d, stamp_id))
        paper = d.xpos[paper_id]
        paper_top = paper[2] + task_mod.PAPER_HALF[2]
        offset = pos - stamp  # stamp's place in the hand, once held
        over_paper = jnp.array([paper[0] + offset[0], paper[1] + offset[1], CARRY_Z])
        lower_z = pos[2] - (stamp[2] - paper_top - 0.01)
        ramp = 0.002 + 0.0005 * es.timer.astype(jnp.float32)
        hold = pos
        targets = jnp.stack(
            [
                grasp + jnp.array([0.0, 0.0, 0.10]),
                grasp,
                hold,
                jnp.array([pos[0], pos[1], CARRY_Z]),
                over_paper,
                jnp.array([over_paper[0], over_paper[1], lower_z]),
                jnp.array([over_paper[0], over_paper[1], pos[2] - ramp]),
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
                es.timer >= 8,
                jnp.abs(pos[2] - CARRY_Z) < 0.01,
                err < 0.006,
                err < 0.004,
                sim.info["pressed"] | (es.timer >= 40),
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
