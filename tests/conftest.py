"""Test-session setup: XLA flags before jax loads, a persistent compile cache, shared fixtures."""
import os
import pathlib

# Four fake CPU devices let the sharding tests build a ('data', 'fsdp', 'tensor') mesh;
# jit places everything else on device 0, so single-device tests are unaffected.
_flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in _flags:
    _flags += " --xla_force_host_platform_device_count=4"
os.environ["XLA_FLAGS"] = _flags.strip()
# Environment batches stay on one device in the suite (its compile times were sized that way);
# tests/test_sim_batching.py splits them over devices explicitly.
os.environ.setdefault("MLA_JAX_ENV_DEVICES", "1")

import mla_jax  # noqa: E402,F401  (adds the CPU fusion-emitter flag before jax is imported)
import jax  # noqa: E402

_cache = pathlib.Path(os.environ.get("MLA_JAX_TEST_CACHE", pathlib.Path.home() / ".cache" / "mla_jax_tests"))
jax.config.update("jax_compilation_cache_dir", str(_cache / "jax"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

SHARED = pathlib.Path(__file__).resolve().parents[2] / "shared"
