"""Batches of environments split over devices, and large batches split into equal calls.

The rig's batched programs (expert rollouts for demonstrations, the fused evaluator, batched
rollouts) are ``vmap``s over environments. On CPU one device runs such a program at about one
core's speed, so :func:`shard_envs` splits the environment batch over the host's CPU devices
(``mla_jax._xla_env`` exposes one per core) with ``jax.shard_map``: every device runs the same
program on its rows, nothing is communicated, and each row's result is the one a single device
gives (the programs are per-environment; see ``tests/test_sim_batching.py``).

Rows are padded (repeating the last) up to a multiple of the devices used and cut off again.
Batches of more than ``max_per_device`` rows per device run as several equal calls: on one CPU
device a vmapped MJX step over 256 environments made no progress in 200 s where 128 ran, so no
single call gets more than 128 per device.

``MLA_JAX_ENV_DEVICES=N`` caps the devices used (``1``: no split, plain ``jit``).
"""
from __future__ import annotations

import math
from typing import Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from mla_jax._xla_env import positive_int_env

ENV_AXIS = "envs"
ENV_DEVICES_ENV = "MLA_JAX_ENV_DEVICES"
MAX_ENVS_PER_DEVICE = 128


def env_devices(limit: Optional[int] = None) -> list:
    """The local devices environment batches are split over: all of the default backend's,
    at most ``limit`` (default ``MLA_JAX_ENV_DEVICES``, else no cap)."""
    if limit is None:
        limit = positive_int_env(ENV_DEVICES_ENV)
    devices = jax.local_devices()
    if limit is not None:
        if limit < 1:
            raise ValueError(f"env device limit must be >= 1, got {limit}")
        devices = devices[:limit]
    return devices


def devices_used(rows: int, devices: Sequence) -> int:
    """How many of ``devices`` a batch of ``rows`` environments is split over."""
    return max(1, min(len(devices), rows))


def _rows(tree) -> int:
    sizes = {np.shape(x)[0] for x in jax.tree_util.tree_leaves(tree)}
    if len(sizes) != 1:
        raise ValueError(f"batched arguments must share one leading (environment) axis, got sizes {sorted(sizes)}")
    return sizes.pop()


def _pad_rows(tree, rows: int):
    def pad(x):
        x = jnp.asarray(x)
        extra = rows - x.shape[0]
        return x if extra == 0 else jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)])

    return jax.tree_util.tree_map(pad, tree)


def shard_envs(fn: Callable, num_batched: int = 1, *, devices: Optional[Sequence] = None,
               max_per_device: int = MAX_ENVS_PER_DEVICE) -> Callable:
    """``fn(*batched, *shared)`` jitted, with the batched arguments split over ``devices``.

    fn: a traceable function whose first ``num_batched`` arguments (pytrees) have a leading
    environment axis B and whose other arguments are the same for every environment; every leaf
    of its output must have the leading axis B too, and row i of the output must depend only on
    row i of the batched inputs (true of ``vmap`` over environments). Returns a function of the
    same signature and result, gathered onto the first device.

    devices: default :func:`env_devices`. With one device and at most ``max_per_device`` rows it
    is plain ``jax.jit(fn)``.
    """
    if num_batched < 1:
        raise ValueError(f"num_batched must be >= 1, got {num_batched}")
    if max_per_device < 1:
        raise ValueError(f"max_per_device must be >= 1, got {max_per_device}")
    devices = list(env_devices() if devices is None else devices)
    plain = jax.jit(fn)
    compiled = {}

    def program(n: int):
        if n == 1:
            return plain
        if n not in compiled:
            mesh = Mesh(np.asarray(devices[:n], dtype=object), (ENV_AXIS,))

            def split(*args):
                specs = tuple(PartitionSpec(ENV_AXIS) for _ in args[:num_batched]) + tuple(
                    PartitionSpec() for _ in args[num_batched:])
                # check_vma=False: MJX's internals are not annotated for shard_map's replication checks.
                return jax.shard_map(fn, mesh=mesh, in_specs=specs, out_specs=PartitionSpec(ENV_AXIS),
                                     check_vma=False)(*args)

            compiled[n] = jax.jit(split)
        return compiled[n]

    def run(*args):
        if len(args) < num_batched:
            raise TypeError(f"expected at least {num_batched} batched argument(s), got {len(args)}")
        batched, shared = args[:num_batched], args[num_batched:]
        rows = _rows(batched)
        n = devices_used(rows, devices)
        calls = math.ceil(rows / (n * max_per_device))
        if calls == 1 and n == 1:
            return plain(*args)
        per_call = n * math.ceil(rows / (calls * n))  # equal calls, each a multiple of n
        outs = []
        for lo in range(0, rows, per_call):
            part = jax.tree_util.tree_map(lambda x: x[lo:lo + per_call], batched)
            taken = min(per_call, rows - lo)
            out = program(n)(*_pad_rows(part, per_call), *shared)
            # gathered onto the first device, where the caller's next (unsplit) jit runs
            outs.append(jax.device_put(jax.tree_util.tree_map(lambda x: x[:taken], out), devices[0]))
        if len(outs) == 1:
            return outs[0]
        return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *outs)

    return run
