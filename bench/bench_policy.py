"""Policy benchmark: DDIM latency with and without the prefix KV cache, forward FLOP/s vs a matmul.

    python bench/bench_policy.py [--presets tiny small] [--batches 1 8] [--repeats 7] [--json out.json]

For each preset and batch size it reports the median latency of ``sample_actions`` (prefix encoded
once, ``[t][x x H]`` re-run per step) and ``sample_actions_uncached`` (full sequence per step),
and their ratio, plus the prefix encoding and one suffix step timed alone. For one full forward it reports the FLOPs XLA counts
(``cost_analysis``), the achieved FLOP/s, and the FLOP/s of a ``jnp.dot`` the shape of the
backbone's MLP projection ([B*T, d] @ [d, mlp]) measured in the same run, as a roofline. Finally
the 7B preset's parameter count from ``jax.eval_shape`` (nothing is allocated).

Timings are medians over ``--repeats`` runs after a compile-and-warm-up run; on a shared machine
compare only the ratios printed by one run.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import mla_jax  # noqa: F401  (XLA flags before jax is imported)
import jax
import jax.numpy as jnp
import numpy as np

from mla_jax.model.config import mla_config
from mla_jax.model.policy import MLAPolicy, init_policy, random_observation, sample_actions, sample_actions_uncached


def _interleaved_medians(fns, repeats: int) -> list[float]:
    """Median seconds of each fn, run in alternation so that load drift hits all of them alike."""
    for fn in fns:
        jax.block_until_ready(fn())  # compile + warm-up
    times = [[] for _ in fns]
    for _ in range(repeats):
        for fn, ts in zip(fns, times):
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            ts.append(time.perf_counter() - t0)
    return [statistics.median(ts) for ts in times]


def _with_random_head(params):
    """The zero-initialised last layer would make every eps 0 and the cached/uncached check vacuous."""
    fc2 = params["params"]["final_layer"]["fc2"]
    fc2 = {"kernel": 0.2 * jax.random.normal(jax.random.key(2), fc2["kernel"].shape), "bias": fc2["bias"]}
    final = {**params["params"]["final_layer"], "fc2": fc2}
    return {**params, "params": {**params["params"], "final_layer": final}}


def bench_sampling(preset: str, batches, repeats: int, num_steps: int) -> list[dict]:
    cfg = mla_config(preset)
    model = MLAPolicy(cfg)
    params = _with_random_head(init_policy(cfg, jax.random.key(0)))
    # The two halves of the cached sampler, timed alone (each call also pays its dispatch).
    encode = jax.jit(lambda p, o: model.apply(p, o, method=MLAPolicy.encode_prefix)[0])
    denoise = jax.jit(lambda p, c, x, t: model.apply(p, c, x, t, method=MLAPolicy.denoise_suffix))
    rows = []
    for b in batches:
        obs = random_observation(cfg, b)
        rng = jax.random.key(1)
        cache = encode(params, obs)
        x = jnp.zeros((b, cfg.action_horizon, cfg.action_dim), jnp.float32)
        t = jnp.zeros((b,), jnp.int32)
        cached, full, prefix, suffix = _interleaved_medians(
            [lambda: sample_actions(model, params, obs, rng, num_steps),
             lambda: sample_actions_uncached(model, params, obs, rng, num_steps),
             lambda: encode(params, obs),
             lambda: denoise(params, cache, x, t)], repeats)
        diff = float(jnp.max(jnp.abs(sample_actions(model, params, obs, rng, num_steps)
                                     - sample_actions_uncached(model, params, obs, rng, num_steps))))
        rows.append(dict(preset=preset, batch=b, num_steps=num_steps, cached_ms=1e3 * cached,
                         uncached_ms=1e3 * full, speedup=full / cached, max_abs_diff=diff,
                         prefix_ms=1e3 * prefix, suffix_step_ms=1e3 * suffix))
        print(f"[{preset} B={b}] DDIM n={num_steps}: cached {1e3 * cached:8.2f} ms  uncached {1e3 * full:8.2f} ms"
              f"  ratio {full / cached:5.2f}x  (max |diff| {diff:.1e}); prefix alone {1e3 * prefix:.2f} ms,"
              f" one suffix step alone {1e3 * suffix:.2f} ms", flush=True)
    return rows


def bench_forward_flops(preset: str, batch: int, repeats: int) -> dict:
    cfg = mla_config(preset)
    model = MLAPolicy(cfg)
    params = init_policy(cfg, jax.random.key(0))
    obs = random_observation(cfg, batch)
    x = jnp.zeros((batch, cfg.action_horizon, cfg.action_dim), jnp.float32)
    t = jnp.zeros((batch,), jnp.int32)
    forward = jax.jit(lambda p, o, x, t: model.apply(p, o, x, t).prediction)
    compiled = forward.lower(params, obs, x, t).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flops = float(cost["flops"])
    m, k, n = batch * cfg.seq_len, cfg.d_model, cfg.llama.mlp_dim
    a = jnp.asarray(np.random.default_rng(0).normal(size=(m, k)), jnp.float32)
    w = jnp.asarray(np.random.default_rng(1).normal(size=(k, n)), jnp.float32)
    dot = jax.jit(jnp.dot)
    seconds, dot_seconds = _interleaved_medians([lambda: compiled(params, obs, x, t), lambda: dot(a, w)], repeats)
    dot_flops = 2.0 * m * k * n
    row = dict(preset=preset, batch=batch, forward_gflop=flops / 1e9, forward_ms=1e3 * seconds,
               forward_gflops_per_s=flops / seconds / 1e9, matmul_shape=[m, k, n],
               matmul_gflops_per_s=dot_flops / dot_seconds / 1e9)
    row["fraction_of_matmul"] = row["forward_gflops_per_s"] / row["matmul_gflops_per_s"]
    print(f"[{preset} B={batch}] forward {flops / 1e9:.3f} GFLOP in {1e3 * seconds:.2f} ms = "
          f"{row['forward_gflops_per_s']:.1f} GFLOP/s; matmul [{m}x{k}]@[{k}x{n}] "
          f"{row['matmul_gflops_per_s']:.1f} GFLOP/s; ratio {row['fraction_of_matmul']:.2f}", flush=True)
    return row


def count_params_abstract(preset: str) -> dict:
    cfg = mla_config(preset)
    shapes = jax.eval_shape(lambda key: init_policy(cfg, key), jax.random.key(0))
    leaves = jax.tree_util.tree_leaves(shapes)
    total = int(sum(np.prod(x.shape) for x in leaves))
    backbone = int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(shapes["params"]["backbone"])))
    print(f"[{preset}] parameters: {total:,} total, {backbone:,} in the backbone (jax.eval_shape)", flush=True)
    return dict(preset=preset, params=total, backbone_params=backbone)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["tiny", "small"])
    parser.add_argument("--batches", nargs="+", type=int, default=[1, 8])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--num-steps", type=int, default=4)
    parser.add_argument("--count-preset", default="7b")
    parser.add_argument("--json", default=None, help="write all rows to this file")
    args = parser.parse_args()
    print(f"devices: {jax.devices()}", flush=True)
    results = dict(sampling=[], forward=[], params=None)
    for preset in args.presets:
        results["sampling"] += bench_sampling(preset, args.batches, args.repeats, args.num_steps)
        results["forward"].append(bench_forward_flops(preset, max(args.batches), args.repeats))
    if args.count_preset:
        results["params"] = count_params_abstract(args.count_preset)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
