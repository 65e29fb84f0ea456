"""Keyframe rules against the scripted experts' phase changes, and the fixture of the fast tests.

Rolls out each task's expert in a batch of environments without rendering
(``make_expert_rollout(..., observe=True, render=False)``), keeps the successful episodes cut at
the ``done`` phase (``expert_episodes``, as ``make_demos`` cuts demonstrations), and matches the
keyframes of each rule ('peract', 'rig') against the frames where the expert's phase changes
(``phase_match_report``: one-to-one within +-``--tolerance`` frames). Prints one JSON line per
task and rule: precision, recall, keyframes and phase changes per episode.

    python bench/bench_keyframes.py [--tasks press_stamp,lift_fragile] [--batch 4] [--seed 1000]
                                    [--write-fixture tests/data/expert_episodes.npz]

``--write-fixture`` stores the first episode of every task (state, tactile, action, arm joint
velocities, phase; reset key ``PRNGKey(seed)``) for tests/test_data_keyframes.py. Record it as the
test suite runs the experts, on one device (``MLA_JAX_ENV_DEVICES=1``): split over two, contact
amplifies float rounding past the slow test's 1e-4 comparison.
Note: PerAct's rule fires about every ``stop_buffer + 1`` = 5 frames on the rig, so with a
+-2 frame tolerance its recall is near 1 by construction; compare precision and counts.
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
from mla_jax.data.config import KeyframeConfig
from mla_jax.data.keyframes import phase_match_report
from mla_jax.sim import experts
from mla_jax.sim.env import make_env
from mla_jax.sim.tasks import TASK_NAMES, get_task


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", default="press_stamp,lift_fragile", help="comma-separated, or 'all'")
    p.add_argument("--batch", type=int, default=4, help="episodes per task (one rollout)")
    p.add_argument("--seed", type=int, default=1000, help="episode i uses PRNGKey(seed + i)")
    p.add_argument("--tolerance", type=int, default=2)
    p.add_argument("--write-fixture", default=None)
    args = p.parse_args(argv)
    enable_compile_cache()
    tasks = list(TASK_NAMES) if args.tasks == "all" else [t for t in args.tasks.split(",") if t]
    fixture = {}
    for task in tasks:
        t0 = time.time()
        env = make_env(get_task(task))
        expert = experts.make_expert(env)
        run = experts.make_expert_rollout(env, expert, env.episode_length, observe=True, render=False)
        keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(args.seed, args.seed + args.batch))
        _, traj = run(keys)
        episodes = experts.expert_episodes(traj, expert.done_phase)
        for mode in ("peract", "rig"):
            r = phase_match_report(episodes, KeyframeConfig(mode=mode), args.tolerance)
            print(json.dumps({"task": task, "rule": mode, "episodes": len(episodes),
                              "precision": round(r["precision"], 3), "recall": round(r["recall"], 3),
                              "keyframes_per_episode": r["keyframes"],
                              "phase_changes_per_episode": r["phase_changes"], "seconds": round(time.time() - t0, 1)}),
                  flush=True)
        if args.write_fixture and episodes:
            ep = episodes[0]
            for k in ("state", "tactile", "action", "joint_vel"):
                fixture[f"{task}/{k}"] = ep[k].astype(np.float32)
            fixture[f"{task}/phase"] = ep["phase"].astype(np.int8)
    if args.write_fixture:
        np.savez_compressed(args.write_fixture, **fixture)
        print(f"fixture: {args.write_fixture}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
