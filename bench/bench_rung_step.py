"""A ladder rung's train step on real demonstrations, with the data path and the compute apart.

    python bench/bench_rung_step.py --data DIR [--rung full|privileged] [--batch 32] [--steps 20] [key=value ...]

DIR is a rig dataset's TFDS version dir (``<demos>/mla_rig_<task>/1.0.0``). The config is
``scripts/ladder.sh``'s for the rung (x0 target, trailing timesteps, EMA, lr 1e-3); extra
``key=value`` arguments override dotted config fields (``model.max_text_len=56
data.tokenizer=bytes`` gives the rig preset's former byte-level text slots). Prints the median
time of ``next(batches)`` alone (early in the first epoch, so it includes processing samples that
the in-memory sample cache serves later: an upper bound; after the first epoch the privileged
rung's batches of 64 came at 2.9 ms)
and of the jitted step alone (blocked until done), over
``--steps`` calls after one compiling call.
"""
import argparse
import ast
import json
import statistics
import time

import mla_jax  # noqa: F401  (XLA flags before jax)
import jax

from mla_jax.compile_cache import enable_compile_cache
from mla_jax.training import sharding as shard_lib
from mla_jax.training.config import default_config
from mla_jax.training.data import make_source
from mla_jax.training.loop import setup, uses_ema
from mla_jax.training.state import create_state
from mla_jax.training.step import jit_train_step


def rung_config(rung: str, data: str, batch: int):
    c = default_config("sft")
    c.batch_size, c.steps = batch, 1000
    c.data.dataset_dirs, c.data.action_source, c.data.anchors = data, "recorded", "all"
    c.model.action_horizon, c.model.prediction_type, c.model.clip_sample = 8, "sample", True
    c.model.timestep_spacing, c.optimizer.ema_decay, c.optimizer.learning_rate = "trailing", 0.999, 1e-3
    if rung == "privileged":
        meta = json.load(open(f"{data}/metadata.json"))
        c.model.preset, c.model.state_dim = "tiny", 7 + 7 * int(meta.get("num_objects", 0))
        c.model.modalities, c.inputs = ("state",), ("state",)
        c.data.privileged_state, c.loss.contrastive_weight = True, 0.0
        c.data.tokenizer, c.data.prompt, c.model.max_text_len = "rig_words", "bare", 12
    else:
        c.model.preset, c.loss.contrastive_weight = "rig", 0.1
    return c


def override(c, assignment: str) -> None:
    key, value = assignment.split("=", 1)
    *path, leaf = key.split(".")
    node = c
    for p in path:
        node = node[p]
    node[leaf] = value if isinstance(node[leaf], str) else ast.literal_eval(value)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True)
    p.add_argument("--rung", choices=("full", "privileged"), default="full")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("overrides", nargs="*", help="dotted config overrides, key=value")
    args = p.parse_args()
    enable_compile_cache()
    c = rung_config(args.rung, args.data, args.batch)
    for assignment in args.overrides:
        override(c, assignment)
    built = setup(c)
    state = jax.jit(lambda q: create_state(q, built.tx, 0, uses_ema(c)), out_shardings=built.state_shardings)(built.params)
    source = make_source(c, built.model, batch_size=args.batch)
    step_fn = jit_train_step(built.modules, built.tx, built.state_shardings, shard_lib.batch_sharding(built.mesh))
    batches = [next(source) for _ in range(4)]  # the step's inputs; the sample cache is still filling
    data_s = []
    for _ in range(args.steps):
        t = time.perf_counter()
        next(source)
        data_s.append(time.perf_counter() - t)
    with jax.set_mesh(built.mesh):
        t = time.perf_counter()
        state, m = step_fn(state, shard_lib.global_batch(batches[0], built.mesh))
        jax.block_until_ready(m)
        compile_s = time.perf_counter() - t
        step_s = []
        for i in range(args.steps):
            batch = shard_lib.global_batch(batches[i % len(batches)], built.mesh)
            t = time.perf_counter()
            state, m = step_fn(state, batch)
            jax.block_until_ready(m)
            step_s.append(time.perf_counter() - t)
    print(json.dumps({"rung": args.rung, "batch": args.batch, "overrides": args.overrides,
                      "prefix_tokens": built.model.prefix_len, "compile_and_first_step_s": round(compile_s, 1),
                      "data_ms_median_first_epoch": round(1e3 * statistics.median(data_s), 1),
                      "step_ms_median": round(1e3 * statistics.median(step_s), 1),
                      "step_ms_min": round(1e3 * min(step_s), 1)}))


if __name__ == "__main__":
    main()
