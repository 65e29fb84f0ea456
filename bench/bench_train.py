"""Train-step speed of a preset and its model FLOP/s relative to a matmul roofline (MFU).

    python bench/bench_train.py [--preset small] [--stage sft] [--batch 8] [--rounds 5]
    python bench/bench_train.py --compare-prefix [--preset small] [--stage sft] [--batch 8] [--repeats 4]
    python bench/bench_train.py --compare-dense [--preset rig] [--batch 32]

Everything is measured in one run on the same machine: the roofline is the FLOP/s of a square
float32 matmul (``--matmul-size``) timed between the train-step rounds, so the ratio holds up
on a noisy machine. Each number is the median over ``--rounds`` rounds. FLOPs per step come
from XLA's cost analysis of the compiled step. The profile part times the pieces of a step
(forward loss, forward + backward, optimizer update, the point tokenizer alone) to say what
limits it.

``--compare-prefix`` instead times the train step of the same batch and parameters twice, with
the shared prefix pass (``config.loss.shared_prefix=True``, the default: the prefix once, the r
noisy suffixes on its KV cache) and with the tiled form (the observation tiled r times through
the full sequence), alternating the two within each round (and which goes first), and prints
both medians, their ratio, the median of the per-round ratios, and XLA's FLOP count of each
compiled step.

``--compare-dense`` times the same step with every ``layers.FlatDense`` (the default: matmuls on
inputs flattened to 2-D) and with plain ``flax.linen.Dense`` on the N-D inputs (same parameters),
alternating within each round.
"""
import argparse
import functools
import statistics
import time

import mla_jax  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np

from mla_jax.training import objective
from mla_jax.training.config import default_config
from mla_jax.training.data import synthetic_batch
from mla_jax.training.loop import setup
from mla_jax.training.state import create_state
from mla_jax.training.step import train_step


def timed(fn, *args, iters):
    out = fn(*args)
    jax.block_until_ready(out)
    t = time.perf_counter()
    for _ in range(iters):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - t) / iters


def flops_of(jitted, *args):
    cost = jitted.lower(*args).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return float(cost.get("flops", float("nan")))


def _alternate(args, steps, state, batch):
    """Per-round step times of each compiled step, alternating which goes first."""
    rows = {name: [] for name in steps}
    names = list(steps)
    for i in range(args.rounds):
        for name in (names if i % 2 == 0 else names[::-1]):
            fn = steps[name]
            rows[name].append(timed(lambda s: fn(s, batch)[1]["loss"], state, iters=args.iters))
    return rows


def compare_dense(args, c):
    """Step time with FlatDense (2-D matmuls) against plain N-D nn.Dense, same parameters."""
    import flax.linen as nn

    from mla_jax.layers import FlatDense

    built = setup(c)
    model, modules, tx = built.model, built.modules, built.tx
    batch = jax.tree.map(jnp.asarray, synthetic_batch(model, args.batch, 0, 0, future=args.stage == "post"))
    state = jax.jit(lambda p_: create_state(p_, tx, 0))(built.params)
    flat_call = FlatDense.__call__
    steps = {}
    try:
        for name, call in (("flat", flat_call), ("nd", nn.Dense.__call__)):
            FlatDense.__call__ = call  # read when the step is traced, below; restored after
            steps[name] = jax.jit(functools.partial(train_step, modules, tx)).lower(state, batch).compile()
    finally:
        FlatDense.__call__ = flat_call
    rows = _alternate(args, steps, state, batch)
    med = {k: statistics.median(v) for k, v in rows.items()}
    per_round = [n / f for f, n in zip(rows["flat"], rows["nd"])]
    print(f"preset={args.preset} stage={args.stage} batch {args.batch} x {args.repeats} repeats; medians of "
          f"{args.rounds} rounds x {args.iters} steps")
    for name in steps:
        print(f"{name:5s} train step {med[name] * 1e3:9.1f} ms  (rounds: {', '.join(f'{x * 1e3:.0f}' for x in rows[name])})")
    print(f"N-D Dense / FlatDense: {med['nd'] / med['flat']:.2f}x (median of the per-round ratios "
          f"{statistics.median(per_round):.2f}x)")


def compare_prefix(args, c):
    """Step time of the shared-prefix and the tiled objective on one batch, and their ratio."""
    built = setup(c)
    model, tx = built.model, built.tx
    batch = jax.tree.map(jnp.asarray, synthetic_batch(model, args.batch, 0, 0, future=args.stage == "post"))
    state = jax.jit(lambda p_: create_state(p_, tx, 0))(built.params)
    steps, flops, compile_s = {}, {}, {}
    for name, shared in (("shared", True), ("tiled", False)):
        cc = c.copy_and_resolve_references()
        cc.loss.shared_prefix = shared
        modules = objective.build_modules(cc, model)
        jitted = jax.jit(functools.partial(train_step, modules, tx))
        t = time.perf_counter()
        compiled = jitted.lower(state, batch).compile()
        compile_s[name] = time.perf_counter() - t
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        flops[name] = float(cost.get("flops", float("nan")))
        steps[name] = compiled
    # alternate which form goes first, so that a load change on a shared machine hits both alike
    rows = _alternate(args, steps, state, batch)
    med = {k: statistics.median(v) for k, v in rows.items()}
    print(f"preset={args.preset} stage={args.stage} batch {args.batch} x {args.repeats} repeats x "
          f"{model.seq_len} tokens (prefix {model.prefix_len}); {jax.device_count()} device(s) "
          f"{jax.devices()[0].platform}; medians of {args.rounds} rounds x {args.iters} steps")
    for name in steps:
        print(f"{name:7s} train step {med[name] * 1e3:9.1f} ms  (rounds: "
              f"{', '.join(f'{x * 1e3:.0f}' for x in rows[name])})  {flops[name] / 1e9:8.2f} GFLOP  "
              f"compile {compile_s[name]:.0f} s")
    per_round = [t / s_ for s_, t in zip(rows["shared"], rows["tiled"])]
    print(f"tiled / shared: step time {med['tiled'] / med['shared']:.2f}x (ratio of medians; median of the "
          f"per-round ratios {statistics.median(per_round):.2f}x: {', '.join(f'{x:.2f}' for x in per_round)}), "
          f"FLOPs {flops['tiled'] / flops['shared']:.2f}x")


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="small")
    p.add_argument("--stage", default="sft", choices=("pretrain", "sft", "post"))
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--repeats", type=int, default=4)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--iters", type=int, default=3)
    p.add_argument("--matmul-size", type=int, default=1024)
    p.add_argument("--compare-prefix", action="store_true",
                   help="time the shared-prefix step against the tiled one (config.loss.shared_prefix)")
    p.add_argument("--compare-dense", action="store_true",
                   help="time the step with FlatDense (2-D matmuls) against plain N-D nn.Dense")
    args = p.parse_args()

    c = default_config(args.stage)
    c.model.preset = args.preset
    c.batch_size = args.batch
    c.loss.diffusion_repeats = args.repeats
    c.mesh.data = 1
    if args.compare_prefix:
        return compare_prefix(args, c)
    if args.compare_dense:
        return compare_dense(args, c)
    built = setup(c)
    model, modules, tx = built.model, built.modules, built.tx
    batch = jax.tree.map(jnp.asarray, synthetic_batch(model, args.batch, 0, 0, future=args.stage == "post"))
    state = jax.jit(lambda p_: create_state(p_, tx, 0))(built.params)
    step = jax.jit(functools.partial(train_step, modules, tx))
    loss_fn = jax.jit(lambda p_, b, r: objective.compute_losses(modules, p_, b, r)[0])
    grad_fn = jax.jit(jax.grad(lambda p_, b, r: objective.compute_losses(modules, p_, b, r)[0]))
    grads = grad_fn(state.params, batch, jax.random.key(0))
    update_fn = jax.jit(lambda g, s, p_: tx.update(g, s, p_))
    has_pc = "point_cloud" in model.modalities
    obs_r = jax.tree.map(lambda x: jnp.concatenate([x] * args.repeats), batch.observation)

    @jax.jit
    def point_tokenizer(params, points):
        return modules.policy.apply({"params": params}, points, method=lambda m, x: m.point_tokenizer(x))

    n = args.matmul_size
    a = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
    matmul = jax.jit(lambda x: x @ x)

    step_flops = flops_of(step, state, batch)
    mm_flops = 2.0 * n ** 3
    rows = {"step": [], "matmul": [], "forward": [], "fwd+bwd": [], "update": [], "point_tokenizer": []}
    for _ in range(args.rounds):
        rows["matmul"].append(timed(matmul, a, iters=args.iters * 3))
        rows["step"].append(timed(lambda s: step(s, batch)[1]["loss"], state, iters=args.iters))
        rows["forward"].append(timed(loss_fn, state.params, batch, jax.random.key(0), iters=args.iters))
        rows["fwd+bwd"].append(timed(grad_fn, state.params, batch, jax.random.key(0), iters=args.iters))
        rows["update"].append(timed(update_fn, grads, state.opt_state, state.params, iters=args.iters))
        if has_pc:
            rows["point_tokenizer"].append(
                timed(point_tokenizer, state.params["policy"], obs_r.point_cloud, iters=args.iters))
    med = {k: statistics.median(v) for k, v in rows.items() if v}
    roofline = mm_flops / med["matmul"]
    model_rate = step_flops / med["step"]
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(state.params))
    print(f"preset={args.preset} stage={args.stage} params={n_params / 1e6:.2f} M, batch {args.batch} x "
          f"{args.repeats} repeats x {model.seq_len} tokens; {jax.device_count()} device(s) "
          f"{jax.devices()[0].platform}; medians of {args.rounds} rounds (noisy shared machine)")
    print(f"train step         {med['step'] * 1e3:9.1f} ms  ({1 / med['step']:.2f} steps/s)")
    print(f"step FLOPs (XLA)   {step_flops / 1e9:9.2f} GFLOP -> {model_rate / 1e9:.2f} GFLOP/s")
    print(f"matmul roofline    {roofline / 1e9:9.2f} GFLOP/s ({n}x{n} f32)")
    print(f"MFU                {model_rate / roofline:9.3f}")
    print("profile (share of one step):")
    for k in ("forward", "fwd+bwd", "update", "point_tokenizer"):
        if k in med:
            print(f"  {k:16s} {med[k] * 1e3:9.1f} ms  {med[k] / med['step']:6.2f}")


if __name__ == "__main__":
    main()
