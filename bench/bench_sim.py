"""Throughput of the MJX rig against MuJoCo C on the same scene.

Scene: the single-arm rig (Panda-like arm + gripper, table, one free 4 cm cube), arm at home
holding position, gripper open, cube on the table (14 candidate contacts, nv = 15).

Measures, each as the median of ``--repeats`` timed runs after one compile:
  * MJX physics: ``jit(scan(vmap(mjx.step)))`` over ``--steps`` steps at B = 1, 16, 64, 256;
  * MJX control steps: ``jit(scan(vmap(env.step)))`` (IK + 20 physics substeps + forward + tactile);
  * MuJoCo C: ``mj_step`` in a Python loop on one thread, and ``mujoco.rollout`` with 2 threads
    at B = 256;
  * rendering: ``jit(vmap(env.observe))`` (64x64 RGB-D ray cast + point cloud: the kept pixels
    re-cast 2 x 2, FPS to 1024 + tactile) frames per second, and the render alone;
  * JIT compile time of each function, and per rig task (``--tasks``): the compile time of one
    control step and of the expert rollout that ``make_demos`` runs (a whole episode of
    expert + physics + rendering for ``--task-batch`` environments), with that rollout's
    control steps per second once compiled.
Ratios are per core: MJX steps/s divided by the machine's core count (XLA's CPU backend
may use them all) against C's single-thread steps/s.

    python bench/bench_sim.py [--steps 50] [--repeats 3] [--batches 1,16,64,256] [--skip-control] [--skip-render]
                              [--tasks all|press_stamp,...] [--task-batch 16] [--only-tasks]

Each measurement is printed as a JSON line when done; the full summary comes last.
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
import mujoco
import numpy as np
from mujoco import mjx
from mujoco import rollout as mj_rollout

from mla_jax.sim import camera
from mla_jax.sim.env import make_env
from mla_jax.sim.scene import GeomSpec, ObjectSpec
from mla_jax.sim.task_api import FreeTask


def _timed(fn, repeats):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def _compile(fn, *args):
    t = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--batches", default="1,16,64,256")
    ap.add_argument("--control-batch", type=int, default=16)
    ap.add_argument("--render-batch", type=int, default=16)
    ap.add_argument("--skip-control", action="store_true")
    ap.add_argument("--skip-render", action="store_true")
    ap.add_argument("--tasks", default="", help="'all' or comma-separated rig tasks to time compiles for")
    ap.add_argument("--task-batch", type=int, default=16)
    ap.add_argument("--only-tasks", action="store_true", help="skip the physics/control/render rows")
    args = ap.parse_args()
    cores = os.cpu_count() or 1
    if args.only_tasks:
        print(json.dumps({"cores": cores, "tasks": task_compile_times(args)}, indent=1))
        return
    cube = ObjectSpec("cube", [GeomSpec("box", (0.02, 0.02, 0.02), mass=0.1)], pos=(0.5, 0.0, 0.02))
    env = make_env(FreeTask([cube]))
    m, mx = env.mj_model, env.mjx_model
    results = {"cores": cores, "steps": args.steps, "repeats": args.repeats, "nv": m.nv}

    # --- MuJoCo C --------------------------------------------------------------------
    state0 = env.reset(jax.random.PRNGKey(0))
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(state0.data.qpos)
    d.ctrl[:] = np.asarray(state0.data.ctrl)
    mujoco.mj_forward(m, d)
    n_c = 4000

    def c_loop():
        dd = mujoco.MjData(m)
        dd.qpos[:], dd.ctrl[:] = d.qpos, d.ctrl
        for _ in range(n_c):
            mujoco.mj_step(m, dd)

    t_c = _timed(c_loop, args.repeats)
    results["c_mj_step_1thread_steps_per_s"] = n_c / t_c
    nb = 256
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    init = np.zeros((nb, mujoco.mj_stateSize(m, spec)))
    mujoco.mj_getState(m, d, init[0], spec)
    init[:] = init[0]
    ctrl = np.broadcast_to(d.ctrl, (nb, args.steps, m.nu)).copy()
    datas = [mujoco.MjData(m) for _ in range(2)]
    t_r = _timed(lambda: mj_rollout.rollout(m, datas, init, ctrl, nstep=args.steps), args.repeats)
    results["c_rollout_2threads_B256_steps_per_s"] = nb * args.steps / t_r
    c_per_core = results["c_mj_step_1thread_steps_per_s"]
    print(json.dumps({k: results[k] for k in list(results)[-2:]}), flush=True)

    # --- MJX physics -----------------------------------------------------------------
    def physics(ds):
        step = jax.vmap(lambda d: mjx.step(mx, d))
        return jax.lax.scan(lambda d, _: (step(d), None), ds, None, length=args.steps)[0]

    for b in [int(x) for x in args.batches.split(",") if x]:
        ds = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), b)).data
        fn, t_compile = _compile(physics, ds)
        t = _timed(lambda: fn(ds), args.repeats)
        sps = b * args.steps / t
        results[f"mjx_physics_B{b}"] = {
            "steps_per_s": sps,
            "per_core_ratio_vs_c": (sps / cores) / c_per_core,
            "compile_s": t_compile,
        }
        print(json.dumps({f"mjx_physics_B{b}": results[f"mjx_physics_B{b}"]}), flush=True)

    # --- MJX control steps (IK + substeps + forward + tactile) -------------------------
    if args.skip_control:
        print(json.dumps(results, indent=1))
        return
    b = args.control_batch
    states = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(1), b))
    actions = jnp.zeros((b, env.action_dim)).at[:, 6].set(1.0)
    n_ctrl = max(1, args.steps // env.substeps)

    def control(states):
        step = jax.vmap(env.step)
        return jax.lax.scan(lambda s, _: (step(s, actions), None), states, None, length=n_ctrl)[0]

    fn, t_compile = _compile(control, states)
    t = _timed(lambda: fn(states), args.repeats)
    results[f"mjx_control_B{b}"] = {
        "control_steps_per_s": b * n_ctrl / t,
        "physics_steps_per_s": b * n_ctrl * env.substeps / t,
        "compile_s": t_compile,
    }
    print(json.dumps({f"mjx_control_B{b}": results[f"mjx_control_B{b}"]}), flush=True)
    if args.skip_render:
        return

    # --- rendering ---------------------------------------------------------------------
    b = args.render_batch
    states = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(2), b))
    fn, t_compile = _compile(jax.vmap(env.observe), states)
    t = _timed(lambda: fn(states), args.repeats)
    results[f"observe_B{b}"] = {"frames_per_s": b / t, "compile_s": t_compile}
    cam = env.scene.main_camera
    render = jax.vmap(lambda s: camera.render(mx, s.data, cam, env.scene.camera_ids[0]))
    fn, t_compile = _compile(render, states)
    t = _timed(lambda: fn(states), args.repeats)
    results[f"render_only_B{b}"] = {"frames_per_s": b / t, "compile_s": t_compile}
    print(json.dumps({k: results[k] for k in (f"observe_B{b}", f"render_only_B{b}")}), flush=True)
    if args.tasks:
        results["tasks"] = task_compile_times(args)
    print(json.dumps(results, indent=1))


def task_compile_times(args) -> dict:
    """Per task: compile time of one batched control step and of the expert's episode rollout."""
    from mla_jax.sim.experts import make_expert, make_expert_rollout
    from mla_jax.sim.tasks import TASK_NAMES, get_task

    names = TASK_NAMES if args.tasks == "all" else [t for t in args.tasks.split(",") if t]
    out = {}
    b = args.task_batch
    for name in names:
        env = make_env(get_task(name))
        keys = jax.random.split(jax.random.PRNGKey(0), b)
        states = jax.vmap(env.reset)(keys)
        actions = jnp.zeros((b, env.action_dim))
        _, t_step = _compile(jax.vmap(env.step), states, actions)
        # one device: the compile time of the program itself (bench_sim_devices.py splits it)
        rollout = make_expert_rollout(env, make_expert(env), env.episode_length, observe=True,
                                      devices=jax.devices()[:1])
        t_first = _timed(lambda: rollout(keys), 1)
        t_run = _timed(lambda: rollout(keys), 1)
        t_rollout = t_first - t_run
        out[name] = {
            "num_arms": env.num_arms,
            "episode_length": env.episode_length,
            "step_compile_s": t_step,
            "expert_rollout_compile_s": t_rollout,
            "expert_rollout_control_steps_per_s": b * env.episode_length / t_run,
        }
        print(json.dumps({f"task_{name}_B{b}": out[name]}), flush=True)
    return out


if __name__ == "__main__":
    main()
