"""A persistent XLA compile cache for the command-line tools.

MJX rollouts and the policy take minutes to compile on a small CPU machine; with the cache a
second ``make_demos`` / ``train.py`` / ``evaluate.py`` run of the same shapes starts at once.
The directory is ``$MLA_JAX_COMPILE_CACHE`` if set (an empty value turns the cache off), else
``~/.cache/mla_jax/jax_compile``. Library code never calls this: caching is the caller's
choice (the tests configure their own cache in ``tests/conftest.py``).
"""
from __future__ import annotations

import os
import pathlib
from typing import Optional

ENV_VAR = "MLA_JAX_COMPILE_CACHE"
DEFAULT_DIR = pathlib.Path.home() / ".cache" / "mla_jax" / "jax_compile"


def enable_compile_cache(path: Optional[str] = None, *, min_compile_seconds: float = 1.0) -> Optional[pathlib.Path]:
    """Points jax's persistent compilation cache at ``path`` (default: see the module docstring).

    Returns the directory in use, or None when the cache is turned off. Programs that compile
    in under ``min_compile_seconds`` are not stored. A cache the process already configured
    (``jax_compilation_cache_dir`` set, as the tests do) is left as it is.
    """
    import jax

    configured = jax.config.jax_compilation_cache_dir
    if configured:
        return pathlib.Path(configured)
    if path is None:
        path = os.environ.get(ENV_VAR, str(DEFAULT_DIR))
    if not path:
        return None
    cache = pathlib.Path(path).expanduser()
    cache.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_seconds))
    return cache
