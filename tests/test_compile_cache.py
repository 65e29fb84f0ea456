"""The command-line tools' persistent compile cache: where it goes, how to turn it off."""
import subprocess
import sys

CODE = """
import jax, jax.numpy as jnp
from mla_jax.compile_cache import enable_compile_cache
print("DIR", enable_compile_cache(min_compile_seconds=0))
print(jax.jit(lambda x: x * 2 + 1)(jnp.arange(3.0)))
"""


def _run(env_value, tmp_path):
    env = {"HOME": str(tmp_path), "PATH": "/usr/bin:/bin", "MLA_JAX_COMPILE_CACHE": env_value}
    out = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout.split("DIR ")[1].split("\n")[0]


def test_cache_dir_from_the_environment_and_filled(tmp_path):
    cache = tmp_path / "cc"
    assert _run(str(cache), tmp_path) == str(cache)
    assert any(cache.iterdir()), "the jitted program was not written to the cache"


def test_empty_value_turns_the_cache_off(tmp_path):
    assert _run("", tmp_path) == "None"
    assert not (tmp_path / ".cache").exists()


def test_an_existing_cache_setting_wins(tmp_path):
    import jax

    from mla_jax.compile_cache import enable_compile_cache

    configured = jax.config.jax_compilation_cache_dir  # the test session's (tests/conftest.py)
    assert configured
    assert str(enable_compile_cache(str(tmp_path / "other"))) == configured
    assert jax.config.jax_compilation_cache_dir == configured and not (tmp_path / "other").exists()
