"""Episodes per second of the fused batched evaluation against two one-environment loops.

Same checkpoint, task and episodes (reset keys) for all three:
  * fused: ``rollout.make_fused_evaluation`` (render -> policy -> IK -> MJX physics, one
    compiled ``scan`` over the episode of a batch of B environments), after a warm-up call
    that compiles it; median of ``--repeats`` timed calls; episodes/s = B / time;
  * C loop: ``mujoco_loop.run_mujoco_loop``'s episode (MuJoCo C physics, jitted observation,
    policy and IK per step for one environment), the jitted pieces warmed up first; median
    per-episode time over ``--loop-episodes`` episodes;
  * MJX loop: ``rollout.make_python_loop`` (the same jitted MJX pieces called per step for
    one environment), compiled by a warm-up episode; median over ``--repeats`` of the
    per-episode time of ``--loop-episodes`` episodes.
The loops run one environment at a time, so their episodes/s does not depend on B: they
run ``--loop-episodes`` episodes (the first ones of the fused batch) and are extrapolated
per episode to the ratios at every B.

The policy is the MLA model of ``--preset`` with random parameters (a trained one with
``--checkpoint``, read by ``evaluate.load_bundle``); ``--expert`` adds the same table for the
task's scripted expert (no rendering). The machine's load is printed with the results:
timings on a shared machine are noisy, hence the medians.

    python bench/bench_eval.py [--preset tiny] [--task press_stamp] [--batches 1,8,32] \
        [--steps 20] [--repeats 3] [--loop-episodes 3] [--expert] [--checkpoint DIR] [--json OUT]
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # evaluate.py at the repo root

import mla_jax  # noqa: E402,F401  (XLA flags before jax)
import jax  # noqa: E402

from mla_jax.evaluation import rollout  # noqa: E402
from mla_jax.evaluation.mujoco_loop import _CSteppedEnv, run_mujoco_episode  # noqa: E402
from mla_jax.sim.env import make_env  # noqa: E402
from mla_jax.sim.tasks import get_task  # noqa: E402


def load_policy(args, task_name: str) -> rollout.PolicyBundle:
    if args.checkpoint is not None:
        import evaluate

        return evaluate.load_bundle(args.checkpoint, task_name)
    from mla_jax.model.config import mla_config
    from mla_jax.model.policy import init_policy
    from mla_jax.tokenizers import TextTokenizer

    config = mla_config(args.preset)
    params = init_policy(config, jax.random.PRNGKey(args.seed))
    return rollout.PolicyBundle(config=config, params=params, action_bounds=None, state_bounds=None,
                                tokenizer=TextTokenizer.byte_level())


def uptime() -> str:
    try:
        return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg()) + f" on {os.cpu_count()} cores"
    except OSError:
        return "load average unavailable"


def time_fused(env, make_controller, keys, policy_key, steps, repeats) -> dict:
    run = rollout.make_fused_evaluation(env, make_controller(keys.shape[0]), steps)
    start = time.perf_counter()
    jax.block_until_ready(run(keys, policy_key))
    compile_s = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(run(keys, policy_key))
        times.append(time.perf_counter() - start)
    median = statistics.median(times)
    return dict(compile_and_first_s=compile_s, batch_s=median, episodes_per_s=keys.shape[0] / median,
                runs_s=times)


def time_c_loop(env, controller, keys, policy_key, steps, episodes) -> dict:
    stepper = _CSteppedEnv(env, controller)
    start = time.perf_counter()
    run_mujoco_episode(stepper, controller, keys[0], policy_key, 2)  # compiles every jitted piece
    compile_s = time.perf_counter() - start
    times = []
    for i in range(episodes):
        start = time.perf_counter()
        run_mujoco_episode(stepper, controller, keys[i], policy_key, steps)
        times.append(time.perf_counter() - start)
    median = statistics.median(times)
    return dict(compile_and_first_s=compile_s, episode_s=median, episodes_per_s=1.0 / median, runs_s=times)


def time_mjx_loop(env, controller, keys, policy_key, steps, episodes, repeats) -> dict:
    loop = rollout.make_python_loop(env, controller, steps)
    loop(keys[:1], policy_key)  # compiles each jitted piece once
    per_episode = []
    for _ in range(repeats):
        start = time.perf_counter()
        loop(keys[:episodes], policy_key)
        per_episode.append((time.perf_counter() - start) / episodes)
    median = statistics.median(per_episode)
    return dict(episode_s=median, episodes_per_s=1.0 / median, runs_s=per_episode)


def bench_controller(label, env, make_controller, args, keys_all, policy_key) -> list:
    rows = []
    one = make_controller(1)
    c_loop = time_c_loop(env, one, keys_all, policy_key, args.steps, args.loop_episodes)
    print(f"[{label}] C loop: {c_loop['episodes_per_s']:.3f} episodes/s "
          f"({c_loop['episode_s']:.2f} s per {args.steps}-step episode; warm-up {c_loop['compile_and_first_s']:.1f} s)",
          flush=True)
    mjx_loop = time_mjx_loop(env, one, keys_all, policy_key, args.steps, args.loop_episodes, args.repeats)
    print(f"[{label}] MJX loop: {mjx_loop['episodes_per_s']:.3f} episodes/s ({mjx_loop['episode_s']:.2f} s per episode)",
          flush=True)
    for b in args.batches:
        fused = time_fused(env, make_controller, keys_all[:b], policy_key, args.steps, args.repeats)
        row = dict(controller=label, batch=b, steps=args.steps, fused=fused, c_loop=c_loop, mjx_loop=mjx_loop,
                   fused_over_c_loop=fused["episodes_per_s"] / c_loop["episodes_per_s"],
                   fused_over_mjx_loop=fused["episodes_per_s"] / mjx_loop["episodes_per_s"], load=uptime())
        print(f"[{label} B={b}] fused {fused['episodes_per_s']:.3f} episodes/s ({fused['batch_s']:.2f} s per batch,"
              f" compile+first {fused['compile_and_first_s']:.1f} s): {row['fused_over_c_loop']:.1f}x the C loop,"
              f" {row['fused_over_mjx_loop']:.1f}x the MJX loop; {row['load']}", flush=True)
        rows.append(row)
    return rows


def print_table(rows) -> None:
    print("\ncontroller  B   steps  fused ep/s  C-loop ep/s  MJX-loop ep/s  fused/C  fused/MJX-loop")
    for r in rows:
        print(f"{r['controller']:<10} {r['batch']:>3} {r['steps']:>6} {r['fused']['episodes_per_s']:>11.3f}"
              f" {r['c_loop']['episodes_per_s']:>12.3f} {r['mjx_loop']['episodes_per_s']:>14.3f}"
              f" {r['fused_over_c_loop']:>8.1f} {r['fused_over_mjx_loop']:>15.1f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="tiny", choices=("tiny", "small"))
    ap.add_argument("--checkpoint", type=pathlib.Path, default=None, help="a trained checkpoint instead of random init")
    ap.add_argument("--task", default="press_stamp")
    ap.add_argument("--batches", default="1,8,32")
    ap.add_argument("--steps", type=int, default=20, help="control steps per episode")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--loop-episodes", type=int, default=3, help="episodes the one-environment loops run")
    ap.add_argument("--ddim-steps", type=int, default=None)
    ap.add_argument("--expert", action="store_true", help="also the scripted expert (no rendering)")
    ap.add_argument("--no-policy", action="store_true", help="only the scripted expert")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", type=pathlib.Path, default=pathlib.Path.home() / ".cache" / "mla_jax_bench",
                    help="persistent JAX compile cache")
    ap.add_argument("--json", type=pathlib.Path, default=None)
    args = ap.parse_args(argv)
    args.batches = [int(b) for b in args.batches.split(",") if b.strip()]
    if min(args.batches) < 1 or args.steps < 1 or args.repeats < 1 or args.loop_episodes < 1:
        ap.error("--batches, --steps, --repeats and --loop-episodes must be >= 1")
    jax.config.update("jax_compilation_cache_dir", str(args.cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

    env = make_env(get_task(args.task))
    keys_all = jax.random.split(jax.random.PRNGKey(args.seed), max(max(args.batches), args.loop_episodes + 1))
    policy_key = jax.random.PRNGKey(args.seed + 1)
    print(f"task {args.task}, {args.steps} control steps per episode ({env.substeps} physics substeps each), "
          f"batches {args.batches}; {uptime()}", flush=True)
    rows = []
    if not args.no_policy:
        bundle = load_policy(args, args.task)
        if bundle.config.num_arms != env.num_arms:
            raise ValueError(f"policy has num_arms={bundle.config.num_arms}, task {args.task!r} has {env.num_arms}")
        ddim = args.ddim_steps or bundle.config.num_ddim_steps
        label = "mla-" + (str(args.checkpoint) if args.checkpoint else args.preset)
        make = lambda b: rollout.mla_policy_controller(bundle, env.instruction, b, num_steps=ddim)
        rows += bench_controller(label, env, make, args, keys_all, policy_key)
    if args.expert or args.no_policy:
        expert = rollout.expert_controller(env)  # batch-agnostic
        rows += bench_controller("expert", env, lambda b: expert, args, keys_all, policy_key)
    print_table(rows)
    print(f"({uptime()} at the end; medians of {args.repeats} runs, loops over {args.loop_episodes} episodes)")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
