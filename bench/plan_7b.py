"""Compile the 7B SFT train step for an 8-device FSDP mesh without allocating any weights.

    python bench/plan_7b.py [--stage sft] [--devices 8] [--batch 8] [--param-dtype float32]

The devices are simulated CPU devices (XLA's host platform device count), so this checks that
the step partitions and how much memory each device needs: parameters, optimizer state and
activations come from ``compiled.memory_analysis()`` of the per-device program. The budget is
80 GB per device (an A100/H100 80GB).
"""
import argparse
import os
import sys
import time

p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
p.add_argument("--stage", default="sft", choices=("pretrain", "sft", "post"))
p.add_argument("--devices", type=int, default=8)
p.add_argument("--batch", type=int, default=8, help="global batch (before the diffusion repeats)")
p.add_argument("--repeats", type=int, default=4, help="diffusion noise repeats per sample")
p.add_argument("--param-dtype", default="float32", choices=("float32", "bfloat16"))
p.add_argument("--no-remat", action="store_true")
p.add_argument("--budget-gb", type=float, default=80.0)
args = p.parse_args()

flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in flags:
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={args.devices}".strip()
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import mla_jax  # noqa: E402,F401  (XLA flags before jax)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from mla_jax.training import sharding as shard_lib  # noqa: E402
from mla_jax.training.config import default_config  # noqa: E402
from mla_jax.training.data import synthetic_batch  # noqa: E402
from mla_jax.training.loop import setup, with_sharding  # noqa: E402
from mla_jax.training.step import jit_train_step  # noqa: E402


def main():
    if jax.device_count() < args.devices:
        sys.exit(f"need {args.devices} devices, jax sees {jax.device_count()} (XLA_FLAGS set too late?)")
    c = default_config(args.stage)
    c.model.preset = "7b"
    c.model.dtype = "bfloat16"
    c.model.param_dtype = args.param_dtype
    c.model.remat = not args.no_remat
    c.batch_size = args.batch
    c.loss.diffusion_repeats = args.repeats
    c.mesh.data, c.mesh.fsdp, c.mesh.tensor = 1, args.devices, 1
    t0 = time.perf_counter()
    built = setup(c, abstract_only=True)
    model, mesh = built.model, built.mesh
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(built.abstract_state.params))
    state = with_sharding(built.abstract_state, built.state_shardings)
    batch_sh = shard_lib.batch_sharding(mesh)
    example = jax.eval_shape(lambda: jax.tree.map(
        jnp.asarray, synthetic_batch(model, args.batch, 0, 0, future=args.stage == "post")))
    batch = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=batch_sh), example)
    step = jit_train_step(built.modules, built.tx, built.state_shardings, batch_sh)
    with mesh:
        lowered = step.lower(state, batch)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    mem = compiled.memory_analysis()
    gb = 1e9
    print(f"stage={args.stage} preset=7b params={n_params / 1e9:.3f} B, sequence {model.seq_len} tokens, "
          f"global batch {args.batch} x {args.repeats} repeats, mesh data=1 fsdp={args.devices} tensor=1, "
          f"compute bf16, params {args.param_dtype}, remat={not args.no_remat}")
    print(f"lower {t1 - t0:.1f}s, compile {t2 - t1:.1f}s")
    fields = ("argument_size_in_bytes", "output_size_in_bytes", "alias_size_in_bytes",
              "temp_size_in_bytes", "generated_code_size_in_bytes")
    for f in fields:
        print(f"  {f:32s} {getattr(mem, f) / gb:8.2f} GB per device")
    # Donated state aliases its outputs, so the peak is arguments + temporaries + non-aliased outputs.
    peak = mem.argument_size_in_bytes + mem.temp_size_in_bytes + mem.output_size_in_bytes - mem.alias_size_in_bytes
    print(f"  peak estimate {peak / gb:.2f} GB per device; budget {args.budget_gb:.0f} GB: "
          f"{'FITS' if peak / gb <= args.budget_gb else 'DOES NOT FIT'}")
    flops = compiled.cost_analysis()
    if isinstance(flops, (list, tuple)):
        flops = flops[0]
    if flops and "flops" in flops:
        print(f"  XLA cost analysis: {flops['flops'] / 1e12:.1f} TFLOP per device per step")
    return 0 if peak / gb <= args.budget_gb else 1


if __name__ == "__main__":
    sys.exit(main())
