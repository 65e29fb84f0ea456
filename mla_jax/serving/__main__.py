"""``python -m mla_jax.serving --checkpoint DIR [--port 8000] [--host 0.0.0.0]``: serve a checkpoint.

Loads the checkpoint once, compiles every batch size up to ``--max-batch`` (warm-up), then serves
openpi's websocket protocol (see ``mla_jax.serving.server``) until interrupted.
"""
from __future__ import annotations

import argparse
import asyncio
import logging
import sys

import mla_jax  # noqa: F401  (XLA flags before jax)
from mla_jax.errors import report_user_errors


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="training workdir or one checkpoint step folder")
    p.add_argument("--host", default="0.0.0.0")
    p.add_argument("--port", type=int, default=8000, help="0: any free port (printed)")
    p.add_argument("--dataset", default="", help="whose action/state statistics to use when the checkpoint has several")
    p.add_argument("--max-batch", type=int, default=8, help="observations run in one policy call")
    p.add_argument("--max-wait-ms", type=float, default=5.0,
                   help="how long the first request of a batch waits for others to join")
    p.add_argument("--no-batching", action="store_true", help="run every request alone")
    p.add_argument("--ddim-steps", type=int, default=None, help="default: the checkpoint's")
    p.add_argument("--noise-scale", type=float, default=None,
                   help="the initial diffusion noise's scale in [0, 1] (default: the checkpoint's eval.noise_scale)")
    p.add_argument("--no-ema", action="store_true", help="serve the raw weights even if the run kept an average")
    p.add_argument("--seed", type=int, default=0, help="of the sampler's noise")
    p.add_argument("--no-warm-up", action="store_true", help="compile on the first request instead of at start")
    args = p.parse_args(argv)
    if args.max_batch < 1 or args.max_wait_ms < 0:
        p.error("--max-batch must be >= 1 and --max-wait-ms >= 0")
    return args


@report_user_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from mla_jax.compile_cache import enable_compile_cache
    from mla_jax.serving.policy import ServedPolicy
    from mla_jax.serving.server import PolicyServer

    enable_compile_cache()
    policy = ServedPolicy(args.checkpoint, dataset=args.dataset, max_batch=args.max_batch,
                          num_steps=args.ddim_steps, seed=args.seed, ema=not args.no_ema,
                          noise_scale=args.noise_scale)
    if not args.no_warm_up:
        print(f"warm-up: compiled batch sizes {policy.buckets} in {policy.warm_up():.1f} s", file=sys.stderr, flush=True)
    server = PolicyServer(policy, host=args.host, port=args.port, max_wait_ms=args.max_wait_ms,
                          batching=not args.no_batching)
    try:
        asyncio.run(server.serve())
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
