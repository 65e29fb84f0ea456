"""Subprocess runs of train.py: kill -9 and resume, SIGTERM, and a 2-process jax.distributed step."""
import json
import os
import pathlib
import signal
import socket
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
BASE = ["--config.model.preset=tiny", "--config.data.synthetic=True", "--config.batch_size=4",
        "--config.loss.diffusion_repeats=2", "--config.log_every=1", "--config.progress_bar=False",
        "--config.mesh.data=1", "--config.optimizer.warmup_steps=1"]


def _train_cmd(workdir, steps, save_every, stage="pretrain"):
    return [sys.executable, str(REPO / "train.py"), f"--config={REPO / 'configs' / f'{stage}.py'}",
            f"--config.workdir={workdir}", f"--config.steps={steps}",
            f"--config.save_every={save_every}", *BASE]


def _losses(workdir):
    rows = [json.loads(x) for x in (pathlib.Path(workdir) / "metrics.jsonl").read_text().splitlines()]
    return {r["step"]: r["loss"] for r in rows}


def _wait_for_checkpoint(workdir, step, proc, timeout=900):
    target = pathlib.Path(workdir) / "checkpoints" / str(step) / "meta"
    t = time.time()
    while not target.exists():
        if proc.poll() is not None:
            raise AssertionError(f"training exited early with {proc.returncode}")
        if time.time() - t > timeout:
            raise AssertionError(f"no checkpoint {target} after {timeout}s")
        time.sleep(0.5)


@pytest.mark.slow
def test_kill9_then_resume_sees_the_same_batches(tmp_path):
    steps = 12
    ref = tmp_path / "ref"
    subprocess.run(_train_cmd(ref, steps, 100), check=True, cwd=REPO, timeout=1200)
    run = tmp_path / "run"
    proc = subprocess.Popen(_train_cmd(run, steps, 2), cwd=REPO)
    try:
        _wait_for_checkpoint(run, 4, proc)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    subprocess.run(_train_cmd(run, steps, 2), check=True, cwd=REPO, timeout=1200)
    want, got = _losses(ref), _losses(run)
    assert sorted(got) == list(range(1, steps + 1))  # steps redone after the kill log the same loss
    for s in range(1, steps + 1):
        assert got[s] == pytest.approx(want[s], rel=1e-6), s


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_stop_signal_saves_before_exit(tmp_path, signum):
    run = tmp_path / "run"
    proc = subprocess.Popen(_train_cmd(run, 10_000, 1_000), cwd=REPO)
    try:
        # wait until it is stepping (first metrics line), then ask it to stop
        t = time.time()
        while not (run / "metrics.jsonl").exists() or not (run / "metrics.jsonl").read_text():
            assert proc.poll() is None and time.time() - t < 900
            time.sleep(0.5)
        proc.send_signal(signum)
        assert proc.wait(timeout=300) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    steps = [int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit()]
    assert steps and 1 <= max(steps) < 10_000


_WORKER = textwrap.dedent("""
    import json, sys
    import mla_jax, jax
    sys.path.insert(0, {tests!r})
    from mla_jax.training import sharding as shard_lib
    from mla_jax.training.config import default_config
    shard_lib.maybe_initialize_distributed(default_config("pretrain").distributed)
    from test_training_sharding import one_step  # after initialize: it queries the devices
    from test_training import tiny_config
    c = tiny_config("pretrain", "/unused", **{{"mesh.data": -1}})
    state, metrics = one_step(c)
    import jax.numpy as jnp
    # one checksum per parameter, computed globally, read from this process's replica
    sums = jax.jit(lambda p: [jnp.sum(jnp.abs(x)) for x in jax.tree.leaves(p)])(state.params)
    sums = [float(x.addressable_data(0)) for x in sums]
    loss = float(metrics["loss"].addressable_data(0))
    if jax.process_index() == 0:
        print("RESULT", json.dumps({{"loss": loss, "devices": jax.device_count(), "w": sums}}))
""")


def _free_port():
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_process_distributed_step_equals_one_process(tmp_path):
    script = tmp_path / "worker.py"
    script.write_text(_WORKER.format(tests=str(REPO / "tests")))
    port = _free_port()
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=1", JAX_PLATFORMS="cpu")

    def launch(i, n, extra):
        e = dict(env, **extra)
        return subprocess.Popen([sys.executable, str(script)], cwd=REPO, env=e, stdout=subprocess.PIPE,
                                text=True)

    dist = {"JAX_COORDINATOR_ADDRESS": f"localhost:{port}", "JAX_NUM_PROCESSES": "2"}
    procs = [launch(i, 2, dict(dist, JAX_PROCESS_ID=str(i))) for i in range(2)]
    outs = [p.communicate(timeout=1200)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    single_env = dict(env, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    single = subprocess.run([sys.executable, str(script)], cwd=REPO, env=single_env, capture_output=True,
                            text=True, timeout=1200, check=True).stdout

    def result(text):
        line = [x for x in text.splitlines() if x.startswith("RESULT")][0]
        return json.loads(line.split(" ", 1)[1])

    two, one = result(outs[0]), result(single)
    assert two["devices"] == 2 and one["devices"] == 2
    assert two["loss"] == pytest.approx(one["loss"], rel=1e-5)
    np.testing.assert_allclose(two["w"], one["w"], rtol=1e-5, atol=1e-7)
