"""XLA flags MLA-JAX needs, applied before jax starts its backends.

MJX kinematics of deep chains (a 7-DoF arm plus gripper) slows down by orders of
magnitude on CPU with jax >= 0.7 unless XLA's CPU fusion emitters are off
(google-deepmind/mujoco#2957). The flag only affects the CPU backend.

The host's cores are also exposed as several CPU devices (``--xla_force_host_platform_device_count``),
so that batched simulation (:mod:`mla_jax.sim.batching`) and data-parallel training split their
batch over them: one CPU device runs a vmapped MJX program on about one core's worth of threads,
while programs that do not shard still use every core through the shared intra-op pool.
``MLA_JAX_HOST_DEVICES=N`` sets the count (``1`` turns the split off); the default is the core
count, at most ``MAX_HOST_DEVICES``. Accelerator backends are unaffected.
"""
from __future__ import annotations

import os
import sys

CPU_FLAGS = ("--xla_cpu_use_fusion_emitters=false",)
HOST_DEVICES_FLAG = "--xla_force_host_platform_device_count"
HOST_DEVICES_ENV = "MLA_JAX_HOST_DEVICES"
MAX_HOST_DEVICES = 8


def positive_int_env(name: str, hint: str = "") -> int | None:
    """The positive integer in environment variable ``name``, None when unset or empty; a value
    that is not one raises ValueError naming the variable (``hint`` is appended)."""
    value = os.environ.get(name, "")
    if not value:
        return None
    try:
        n = int(value)
    except ValueError:
        raise ValueError(f"{name}={value!r} is not an integer{hint}") from None
    if n < 1:
        raise ValueError(f"{name}={value!r} must be >= 1{hint}")
    return n


def host_device_count() -> int:
    """The number of CPU devices to expose: ``MLA_JAX_HOST_DEVICES`` or the core count (capped)."""
    n = positive_int_env(HOST_DEVICES_ENV, " (1 turns the split off)")
    if n is not None:
        return n
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(cores, MAX_HOST_DEVICES))


def _jax_backends_started() -> bool:
    """Whether XLA_FLAGS can no longer take effect: jax has started a backend (importing jax
    alone does not; XLA reads the flags when the first backend starts)."""
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge
        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):  # a jax without the query: assume the worst
        return True


def apply_xla_flags() -> None:
    """Adds CPU_FLAGS and the host device count to XLA_FLAGS unless jax's backends have already
    started (then the flags could not take effect, and a warning says so) or the user set them.

    Also quiets TensorFlow's C++ logging (the data pipeline only reads records with it) to
    warnings and errors, unless TF_CPP_MIN_LOG_LEVEL is set.
    """
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    if _jax_backends_started():
        if CPU_FLAGS[0].split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
            import warnings
            warnings.warn("mla_jax was imported after jax had started its backends, so its XLA flags "
                          f"({' '.join(CPU_FLAGS)}, {HOST_DEVICES_FLAG}) are not in effect: MJX on CPU "
                          "compiles and runs far slower. Import mla_jax before running any jax code, "
                          "or set XLA_FLAGS yourself.", RuntimeWarning, stacklevel=3)
        return
    flags = os.environ.get("XLA_FLAGS", "")
    for flag in CPU_FLAGS:
        name = flag.split("=")[0]
        if name not in flags:
            flags = f"{flags} {flag}".strip()
    if HOST_DEVICES_FLAG not in flags:
        flags = f"{flags} {HOST_DEVICES_FLAG}={host_device_count()}".strip()
    os.environ["XLA_FLAGS"] = flags
