"""Frames/s of the rig's observation (``jit(vmap(env.observe))``) with the former and the current
point cloud, timed round-robin in one process so that a shared machine's load hits all alike.

Configurations, on one task's reset states at batch ``--batch``:
  * before: the default front camera, the former crop (table top kept) and the 64 x 64 image's
    own hits (``Workspace(low=(0.05, -0.6, -0.005), high=(0.95, 0.6, 0.7), drop_groups=(), supersample=1)``);
  * the current crop with the 64 x 64 hits (``supersample=1``), on the task's camera;
  * after: the task's camera and the default ``Workspace`` (kept pixels re-cast 2 x 2);
  * the 64 x 64 RGB-D ray cast alone (``camera.render``).

    python bench/bench_render.py [--task lift_fragile] [--batch 8] [--repeats 8]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import mla_jax  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp

from mla_jax.sim import camera
from mla_jax.sim.env import make_env
from mla_jax.sim.scene import CameraSpec
from mla_jax.sim.tasks import get_task

FORMER = camera.Workspace(low=(0.05, -0.6, -0.005), high=(0.95, 0.6, 0.7), drop_groups=(), supersample=1,
                          max_candidates=4096)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="lift_fragile")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=8)
    args = ap.parse_args()
    configs = {
        "before: front camera, table kept, 64x64 hits": (CameraSpec(), FORMER),
        "task camera, current crop, 64x64 hits": (None, camera.Workspace(supersample=1)),
        "after: task camera, current crop, 2x2 re-cast": (None, camera.Workspace()),
    }
    fns = {}
    for name, (cam, ws) in configs.items():
        task = get_task(args.task)
        if cam is not None:
            task.camera = cam
        env = make_env(task, workspace=ws)
        states = jax.jit(jax.vmap(env.reset))(jax.vmap(jax.random.PRNGKey)(jnp.arange(args.batch)))
        fns[name] = (jax.jit(jax.vmap(env.observe)).lower(states).compile(), states)
        if name.startswith("after"):
            render = jax.vmap(lambda s: camera.render(env.mjx_model, s.data, env.scene.main_camera, env.scene.camera_ids[0]))
            fns["64x64 RGB-D ray cast alone"] = (jax.jit(render), states)
    times = {k: [] for k in fns}
    for _ in range(args.repeats):
        for k, (fn, states) in fns.items():
            jax.block_until_ready(fn(states))
            t = time.perf_counter()
            jax.block_until_ready(fn(states))
            times[k].append(time.perf_counter() - t)
    for k, ts in times.items():
        print(json.dumps({"task": args.task, "config": k, "frames_per_s_median": round(args.batch / statistics.median(ts), 1),
                          "frames_per_s_best": round(args.batch / min(ts), 1), "load": round(os.getloadavg()[0], 1)}))


if __name__ == "__main__":
    main()
