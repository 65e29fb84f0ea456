"""The rig's batched programs on one CPU device against the same programs split over all of them.

    python bench/bench_sim_devices.py [--task press_stamp] [--batch 16] [--repeats 3] [--steps 0]

Times, as medians of ``--repeats`` runs after one compiling run, in one process:
  * the expert rollout that ``make_demos`` runs (expert + physics + rendering every step);
  * the fused evaluator driving the task's expert (physics only, no rendering);
each with ``devices=jax.devices()[:1]`` and with every host CPU device
(``mla_jax.sim.batching.shard_envs``), and prints the ratio and the largest and mean differences
between the two runs' outputs: the programs differ in float rounding only, which contact-rich
episodes can amplify over a hundred steps (compare the successes). ``--steps 0`` runs whole episodes.
The host's device count comes from ``MLA_JAX_HOST_DEVICES`` (default: one per core).
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import mla_jax  # noqa: F401  (XLA flags before jax)
import jax
import numpy as np

from mla_jax.evaluation import rollout
from mla_jax.sim.env import make_env
from mla_jax.sim.experts import make_expert, make_expert_rollout
from mla_jax.sim.tasks import get_task


def timed(fn, repeats: int) -> tuple[float, float, object]:
    t = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return first, statistics.median(times), out


def compare(label, make, keys, repeats, rows_per_run, outputs) -> dict:
    row = {}
    results = {}
    for name, devices in (("one_device", jax.devices()[:1]), ("all_devices", jax.devices())):
        run = make(devices)  # built once: each build compiles anew
        first, median, out = timed(lambda: run(keys), repeats)
        results[name] = out
        row[name] = {"devices": len(devices), "compile_and_first_s": round(first, 1), "median_s": round(median, 3),
                     "per_s": round(rows_per_run / median, 1)}
    a, b = (outputs(results[k]) for k in ("one_device", "all_devices"))
    row["speedup"] = round(row["one_device"]["median_s"] / row["all_devices"]["median_s"], 2)
    diff = {k: np.abs(np.asarray(a[k], np.float64) - np.asarray(b[k], np.float64)) for k in a}
    row["max_abs_diff"] = {k: float(d.max()) for k, d in diff.items()}
    row["mean_abs_diff"] = {k: float(d.mean()) for k, d in diff.items()}
    print(json.dumps({label: row}), flush=True)
    return row


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="press_stamp")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--steps", type=int, default=0, help="control steps per episode (0: the task's length)")
    args = p.parse_args()
    env = make_env(get_task(args.task))
    steps = args.steps or env.episode_length
    keys = jax.random.split(jax.random.PRNGKey(0), args.batch)
    print(json.dumps({"task": args.task, "batch": args.batch, "steps": steps, "devices": jax.device_count(),
                      "platform": jax.devices()[0].platform}), flush=True)
    expert = make_expert(env)
    demos = compare(
        "expert_rollout_rendered",
        lambda devices: make_expert_rollout(env, expert, steps, observe=True, devices=devices),
        keys, args.repeats, args.batch * steps,
        lambda out: {"state": out[1].observation.state, "image": out[1].observation.image, "action": out[1].action,
                     "success": out[1].success[:, -1].astype(np.float32)})
    controller = rollout.expert_controller(env)
    fused = compare(
        "fused_evaluation_expert",
        lambda devices: (lambda run: lambda k: run(k, jax.random.PRNGKey(1)))(
            rollout.make_fused_evaluation(env, controller, steps, devices=devices)),
        keys, args.repeats, args.batch,
        lambda out: {"progress": out.progress, "success": out.success.astype(np.float32)})
    print(json.dumps({"summary": {"expert_rollout_speedup": demos["speedup"],
                                  "fused_evaluation_speedup": fused["speedup"]}}))


if __name__ == "__main__":
    main()
