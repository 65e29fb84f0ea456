"""Regression guard for the CPU fusion-emitter flag MJX needs (google-deepmind/mujoco#2957).

Without ``--xla_cpu_use_fusion_emitters=false`` a 9-deep hinge chain's kinematics takes
seconds per call on CPU with jax >= 0.7; with it, about a millisecond. XLA aborts on unknown
flags, so running any jitted function at all also checks that the flag still exists.
"""
import os
import subprocess
import sys
import time

import mla_jax  # noqa: F401  (sets the flag before jax is imported)
import jax
import mujoco
import numpy as np
from mujoco import mjx


def _chain_xml(depth: int) -> str:
    body = ""
    for i in reversed(range(depth)):
        body = (
            f'<body name="l{i}" pos="0 0 0.1"><joint name="j{i}" type="hinge" axis="0 1 0"/>'
            f'<geom type="capsule" size="0.02" fromto="0 0 0 0 0 0.1" contype="0" conaffinity="0"/>{body}</body>'
        )
    return f'<mujoco><asset><material name="m"/></asset><worldbody>{body}</worldbody></mujoco>'


def test_flag_is_set_after_import():
    assert "--xla_cpu_use_fusion_emitters=false" in os.environ["XLA_FLAGS"]


def test_deep_chain_forward_is_fast():
    m = mujoco.MjModel.from_xml_string(_chain_xml(9))
    mx = mjx.put_model(m)
    d = mjx.make_data(mx).replace(qpos=jax.numpy.full((9,), 0.1))
    fwd = jax.jit(lambda d: mjx.forward(mx, d))
    jax.block_until_ready(fwd(d))  # compile
    times = []
    for _ in range(5):
        t = time.perf_counter()
        jax.block_until_ready(fwd(d))
        times.append(time.perf_counter() - t)
    assert np.median(times) < 0.05, f"mjx.forward of a 9-deep chain took {np.median(times) * 1e3:.1f} ms"
    # And it computes the right thing: the tip of the chain matches C MuJoCo.
    dc = mujoco.MjData(m)
    dc.qpos[:] = 0.1
    mujoco.mj_forward(m, dc)
    np.testing.assert_allclose(np.asarray(fwd(d).xpos), dc.xpos, atol=1e-5)


def _devices_in_a_fresh_process(code: str = "import mla_jax, jax, os; print(jax.device_count(), os.environ['XLA_FLAGS'])",
                                **env_vars) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "MLA_JAX_HOST_DEVICES")}
    env.update(env_vars, JAX_PLATFORMS="cpu")
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)


def test_host_cores_become_devices_unless_turned_off():
    from mla_jax._xla_env import MAX_HOST_DEVICES

    cores = len(os.sched_getaffinity(0))
    out = _devices_in_a_fresh_process()
    assert out.returncode == 0, out.stderr
    assert int(out.stdout.split()[0]) == min(cores, MAX_HOST_DEVICES)
    assert int(_devices_in_a_fresh_process(MLA_JAX_HOST_DEVICES="3").stdout.split()[0]) == 3
    assert int(_devices_in_a_fresh_process(MLA_JAX_HOST_DEVICES="1").stdout.split()[0]) == 1
    # a user's own device-count flag wins
    mine = _devices_in_a_fresh_process(XLA_FLAGS="--xla_force_host_platform_device_count=2", MLA_JAX_HOST_DEVICES="5")
    assert int(mine.stdout.split()[0]) == 2
    bad = _devices_in_a_fresh_process(MLA_JAX_HOST_DEVICES="many")
    assert bad.returncode != 0 and "MLA_JAX_HOST_DEVICES='many'" in bad.stderr


def test_flags_apply_when_jax_is_imported_first_and_warn_once_its_backend_runs():
    # importing jax starts no backend: the flags still take effect
    first = _devices_in_a_fresh_process("import jax, os, mla_jax; print(jax.device_count(), os.environ['XLA_FLAGS'])",
                                        MLA_JAX_HOST_DEVICES="2")
    assert first.returncode == 0, first.stderr
    assert first.stdout.split()[0] == "2" and "--xla_cpu_use_fusion_emitters=false" in first.stdout
    # a backend already running cannot take them: the user is told, not left with a slow MJX
    late = _devices_in_a_fresh_process("import jax; jax.numpy.zeros(1); import mla_jax; print(jax.device_count())",
                                       MLA_JAX_HOST_DEVICES="2")
    assert late.returncode == 0, late.stderr
    assert late.stdout.split()[0] == "1" and "imported after jax had started its backends" in late.stderr
