"""How far off can a grasp be? The scripted expert aims at a shifted object, closed loop.

While the expert approaches (its first two phases: above the object, then down to it) it reads
the object's pose shifted by an offset in the object's own frame (x: across the pinch, the
direction the fingers close in; y: along it; z: up) or turned by a yaw; from the grasp on it
reads the true pose. The rows show how much error a policy's approach can carry before the grasp
(``lifted``) or the whole task (``success``) fails: the target a cloned policy must hit.

    python bench/bench_grasp_tolerance.py --task press_stamp [--episodes 8] [--seed 0]

One rollout of every case's episodes together (the same reset keys in every case). Prints a
JSON line per case.
"""
from __future__ import annotations

import argparse
import json
import time

import mla_jax  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np

from mla_jax.compile_cache import enable_compile_cache
from mla_jax.sim import control, experts
from mla_jax.sim.env import make_batched_rollout, make_env
from mla_jax.sim.experts.base import initial_expert_state
from mla_jax.sim.tasks import get_task

# the object the expert grasps, per task
GRASPED = {"press_stamp": "stamp", "press_stamp_hidden": "stamp", "lift_fragile": "fragile"}
APPROACH_PHASES = 1  # phases 0 and 1 (above, descend) read the shifted pose
# (dx, dy, dz) metres in the object's frame, yaw radians
CASES = ((0, 0, 0, 0), (0.004, 0, 0, 0), (0.008, 0, 0, 0), (0.012, 0, 0, 0), (0.016, 0, 0, 0),
         (0, 0.006, 0, 0), (0, 0.012, 0, 0), (0, 0.016, 0, 0), (0, 0, -0.01, 0), (0, 0, 0.01, 0),
         (0, 0, 0, 0.1), (0, 0, 0, 0.2))


def shifted_expert_act(expert, body: int):
    """``act(expert_state, sim, offset f32[4]) -> (action, expert_state)``: ``expert.act`` with
    the pose of ``body`` shifted by ``offset`` (dx, dy, dz in its frame; yaw) while approaching."""

    def act(es, sim, offset):
        d = sim.data
        c, s = jnp.cos(offset[3]), jnp.sin(offset[3])
        turn = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], jnp.float32)
        rot = d.xmat[body].reshape(3, 3)
        approaching = es.phase <= APPROACH_PHASES
        xpos = d.xpos.at[body].set(jnp.where(approaching, d.xpos[body] + rot @ offset[:3], d.xpos[body]))
        xmat = d.xmat.at[body].set(jnp.where(approaching, (turn @ rot).reshape(d.xmat[body].shape), d.xmat[body]))
        return expert.act(es, sim.replace(data=d.replace(xpos=xpos, xmat=xmat)))

    return act


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="press_stamp", choices=sorted(GRASPED))
    p.add_argument("--episodes", type=int, default=8, help="reset keys per case")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    enable_compile_cache()
    env = make_env(get_task(args.task))
    act = shifted_expert_act(experts.make_expert(env), env.scene.object_body_ids[GRASPED[args.task]])

    def init_one(row):
        return env.reset(row["key"]), initial_expert_state(), row["offset"]

    def step_one(carry, t):
        sim, es, offset = carry
        action, es = act(es, sim, offset)
        nxt = env.step(sim, control.clip_actions(action, env.num_arms))
        return (nxt, es, offset), dict(success=env.success(nxt), lifted=nxt.info["lifted"])

    n = args.episodes
    keys = jax.random.split(jax.random.PRNGKey(args.seed), n)
    rows = dict(key=jnp.concatenate([keys] * len(CASES)), offset=jnp.repeat(jnp.asarray(CASES, jnp.float32), n, axis=0))
    t0 = time.time()
    _, out = make_batched_rollout(init_one, step_one, env.episode_length)(rows)
    success = np.asarray(out["success"][:, -1]).reshape(len(CASES), n)
    lifted = np.asarray(out["lifted"][:, -1]).reshape(len(CASES), n)
    seconds = round(time.time() - t0, 1)
    for (dx, dy, dz, yaw), s, lift in zip(CASES, success, lifted):
        print(json.dumps({"task": args.task, "dx_mm": dx * 1e3, "dy_mm": dy * 1e3, "dz_mm": dz * 1e3, "yaw": yaw,
                          "lifted": int(lift.sum()), "success": int(s.sum()), "episodes": n, "seconds": seconds}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
