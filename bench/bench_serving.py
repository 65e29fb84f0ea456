"""Policy server throughput and latency: 1, 8 and 32 concurrent clients, batched vs one request at a time.

    python bench/bench_serving.py [--checkpoint DIR] [--preset rig] [--clients 1,8,32] [--requests 12]

Without ``--checkpoint`` it serves an untrained policy of ``--preset`` (all modalities, rig
statistics) so that the figures measure serving, not a particular run. Each client sends
``--requests`` observations one after another over its own connection; the server runs with
batching (``--max-batch``, ``--max-wait-ms``) and, in the same run, without. The in-process
baseline calls ``ServedPolicy.infer`` directly on one request (no websocket, no msgpack), and on
batches of each bucket size: its cost per observation bounds what coalescing requests can give.
One line of JSON per setting.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import pathlib
import statistics
import sys
import tempfile
import threading
import time

import mla_jax  # noqa: F401  (XLA flags before jax)
import numpy as np


def random_checkpoint(workdir: pathlib.Path, preset: str) -> pathlib.Path:
    from mla_jax.data.normalization import Bounds, DatasetStatistics
    from mla_jax.tokenizers.text import TextTokenizer
    from mla_jax.training import checkpoints
    from mla_jax.training.config import default_config
    from mla_jax.training.loop import setup
    from mla_jax.training.state import create_state

    c = default_config("sft")
    c.model.preset, c.model.action_horizon, c.workdir, c.mesh.data = preset, 8, str(workdir), 1
    built = setup(c)
    state = create_state(built.params, built.tx, 0, False)
    rng = np.random.default_rng(0)
    bounds = Bounds.from_samples(rng.uniform(-0.02, 0.02, (100, 7)).astype(np.float32), rule="minmax", margin=0.0)
    stats = {"mla_rig_press_stamp": DatasetStatistics(action=bounds, state=bounds, num_transitions=100,
                                                      num_episodes=1)}
    saver = checkpoints.Checkpointer(workdir)
    saver.save(1, state, checkpoints.make_meta(c, built.model, stats, TextTokenizer.byte_level(), 1), force=True)
    saver.close()
    return workdir


def run_clients(uri: str, request: dict, clients: int, per_client: int) -> dict:
    from mla_jax.serving.client import PolicyClient

    latencies, lock = [], threading.Lock()
    connections = [PolicyClient(uri) for _ in range(clients)]
    barrier = threading.Barrier(clients)

    def worker(client):
        barrier.wait()
        for _ in range(per_client):
            t = time.perf_counter()
            client.infer(request)
            with lock:
                latencies.append(time.perf_counter() - t)

    threads = [threading.Thread(target=worker, args=(c,)) for c in connections]
    start = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    for c in connections:
        c.close()
    ms = np.asarray(latencies) * 1000
    return {"requests_per_s": len(latencies) / wall, "p50_ms": float(np.percentile(ms, 50)),
            "p99_ms": float(np.percentile(ms, 99))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default="")
    p.add_argument("--preset", default="rig")
    p.add_argument("--clients", default="1,8,32")
    p.add_argument("--requests", type=int, default=12, help="per client")
    p.add_argument("--max-batch", type=int, default=32)
    p.add_argument("--max-wait-ms", type=float, default=5.0)
    p.add_argument("--rounds", type=int, default=3, help="repeats of each setting (medians reported)")
    args = p.parse_args(argv)

    from mla_jax.compile_cache import enable_compile_cache
    from mla_jax.serving.policy import ServedPolicy
    from mla_jax.serving.server import PolicyServer

    enable_compile_cache()
    tmp = tempfile.TemporaryDirectory()
    checkpoint = args.checkpoint or random_checkpoint(pathlib.Path(tmp.name), args.preset)
    policy = ServedPolicy(checkpoint, max_batch=args.max_batch)
    print(f"warm-up {policy.warm_up():.1f} s (batch sizes {policy.buckets})", file=sys.stderr)
    request = policy.example_request()
    one = [policy.validate(request)]

    def median_call_ms(requests, repeats):
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            policy.infer(requests)
            times.append(time.perf_counter() - t)
        return statistics.median(times) * 1000

    in_process_ms = median_call_ms(one, 20)
    print(json.dumps({"setting": "in-process ServedPolicy.infer, 1 request", "p50_ms": round(in_process_ms, 2)}))
    # The most batching can give: the policy's own cost per observation in one call of each size
    # (no server). Where it does not fall with the batch, coalescing requests cannot pay.
    for size in sorted(b for b in policy.buckets if b > 1 and (b <= 8 or b == policy.max_batch)):
        per = median_call_ms(one * size, 7) / size
        print(json.dumps({"setting": f"in-process ServedPolicy.infer, batch {size}", "ms_per_observation": round(per, 2),
                          "speedup_over_batch_1": round(in_process_ms / per, 2)}))

    counts = [int(c) for c in args.clients.split(",")]
    for batching in (True, False):
        server = PolicyServer(policy, host="127.0.0.1", port=0, max_wait_ms=args.max_wait_ms, batching=batching)
        loop = asyncio.new_event_loop()
        ready, stop = asyncio.Event(), asyncio.Event()
        thread = threading.Thread(target=lambda: loop.run_until_complete(server.serve(ready, stop)), daemon=True)
        thread.start()
        while not ready.is_set():
            time.sleep(0.05)
        uri = f"ws://127.0.0.1:{server.port}"
        for clients in counts:
            rounds = [run_clients(uri, request, clients, args.requests) for _ in range(args.rounds)]
            row = {k: round(statistics.median(r[k] for r in rounds), 2) for k in rounds[0]}
            print(json.dumps({"setting": f"server, {'batched' if batching else 'one at a time'}", "clients": clients,
                              **row}), flush=True)
            if clients == 1 and not batching:
                overhead = row["p50_ms"] - in_process_ms
                print(json.dumps({"setting": "protocol overhead (1 client, p50 - in-process)",
                                  "ms": round(overhead, 2)}))
        loop.call_soon_threadsafe(stop.set)
        thread.join(timeout=30)
    return 0


if __name__ == "__main__":
    sys.exit(main())
