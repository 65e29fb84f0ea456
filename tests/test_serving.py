"""The policy server: wire format, validation, openpi's protocol, batching, bad input, concurrency."""
import asyncio
import threading

import jax
import numpy as np
import pytest

from mla_jax.serving import msgpack_numpy
from mla_jax.serving.policy import RequestError, ServedPolicy

TASK_DATASET = "mla_rig_press_stamp"


def test_wire_format_by_hand():
    """The byte layout openpi's msgpack_numpy uses, decoded by plain msgpack (no hook)."""
    import msgpack

    a = np.arange(6, dtype="<f4").reshape(2, 3)
    raw = msgpack.unpackb(msgpack_numpy.packb({"a": a, "s": np.int16(7)}), raw=False)
    assert raw["a"] == {b"__ndarray__": True, b"data": a.tobytes(), b"dtype": "<f4", b"shape": [2, 3]}
    assert raw["s"] == {b"__npgeneric__": True, b"data": 7, b"dtype": "<i2"}
    back = msgpack_numpy.unpackb(msgpack_numpy.packb({"a": a, "s": np.int16(7), "t": "x"}))
    np.testing.assert_array_equal(back["a"], a)
    assert back["s"] == np.int16(7) and back["s"].dtype == np.int16 and back["t"] == "x"
    for bad in (np.array([1 + 2j]), np.array([object()], dtype=object), np.zeros(2, dtype=[("x", "<f4")])):
        with pytest.raises(msgpack_numpy.WireFormatError, match="not supported"):
            msgpack_numpy.packb({"x": bad})
    with pytest.raises(msgpack_numpy.WireFormatError, match="needs 24 bytes"):
        msgpack_numpy.unpackb(msgpack.packb({"a": {b"__ndarray__": True, b"data": b"12", b"dtype": "<f4",
                                                   b"shape": [2, 3]}}, use_bin_type=True))
    with pytest.raises(msgpack_numpy.WireFormatError, match="not a msgpack message"):
        msgpack_numpy.unpackb(b"\xc1not msgpack")


def _tiny_checkpoint(workdir, **overrides):
    """A tiny all-modality policy checkpoint with rig statistics and the byte-level tokenizer."""
    from mla_jax.data.normalization import Bounds, DatasetStatistics
    from mla_jax.tokenizers.text import TextTokenizer
    from mla_jax.training import checkpoints
    from mla_jax.training.loop import setup
    from mla_jax.training.state import create_state
    from test_training import tiny_config

    config = tiny_config("sft", workdir, **{"model.action_horizon": 4, "mesh.data": 1, **overrides})
    built = setup(config)
    state = create_state(built.params, built.tx, 0, False)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.02, 0.02, (100, 7)).astype(np.float32)
    actions[:, 6] = rng.integers(0, 2, 100)
    stats = {TASK_DATASET: DatasetStatistics(
        action=Bounds.from_samples(actions, rule="minmax", margin=0.0),
        state=Bounds.from_samples(rng.normal(size=(100, 7)).astype(np.float32), rule="minmax"),
        num_transitions=100, num_episodes=2)}
    saver = checkpoints.Checkpointer(workdir)
    saver.save(1, state, checkpoints.make_meta(config, built.model, stats, TextTokenizer.byte_level(), 1),
               force=True)
    saver.close()
    return workdir


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return _tiny_checkpoint(tmp_path_factory.mktemp("served"))


@pytest.fixture(scope="module")
def policy(checkpoint):
    p = ServedPolicy(checkpoint, max_batch=4)
    p.warm_up()
    return p


def test_metadata_and_validation_name_the_key(policy):
    meta = policy.metadata()
    assert meta["action"]["shape"] == [4, 7] and meta["action_horizon"] == 4 and meta["control_hz"] == 10.0
    assert set(meta["observation"]) == {"observation/image", "observation/point_cloud", "observation/tactile",
                                        "observation/state", "prompt"}
    good = policy.example_request()
    policy.validate(good)
    cases = [
        ({k: v for k, v in good.items() if k != "observation/tactile"}, r"missing key\(s\) \['observation/tactile'\]"),
        ({**good, "observation/state": np.zeros(6, np.float32)}, r"observation/state: expected shape \[7\]"),
        ({**good, "observation/image": good["observation/image"].astype(np.float32)},
         "observation/image: expected dtype uint8, found float32"),
        ({**good, "observation/tactile": np.full((1, 12), np.nan, np.float32)}, "observation/tactile: contains NaN"),
        ({**good, "observation/bogus": 1}, r"unknown key\(s\) \['observation/bogus'\]"),
        ({**good, "prompt": 3}, "prompt: expected a non-empty string"),
        ([1, 2], "must be a map"),
    ]
    for request, match in cases:
        with pytest.raises(RequestError, match=match):
            policy.validate(request)
    # LIBERO-style clients may send a wrist image: accepted, not used
    policy.validate({**good, "observation/wrist_image": good["observation/image"]})


def test_hand_frame_policies_ask_for_the_fingertips_and_get_them(tmp_path):
    served = ServedPolicy(_tiny_checkpoint(tmp_path, **{"model.point_position_embedding": "hand"}), max_batch=2)
    assert "observation/fingertip_pos" in served.metadata()["observation"]
    good = served.example_request()
    assert good["observation/fingertip_pos"].shape == (1, 3)
    with pytest.raises(RequestError, match=r"missing key\(s\) \['observation/fingertip_pos'\]"):
        served.validate({k: v for k, v in good.items() if k != "observation/fingertip_pos"})
    tips = np.array([[0.4, -0.1, 0.2]], np.float32)
    rig, _, _ = served._stack([served.validate({**good, "observation/fingertip_pos": tips})], 2)
    np.testing.assert_array_equal(rig.fingertip_pos, np.stack([tips, tips]))


def test_the_checkpoints_noise_scale_is_served_and_can_be_overridden(tmp_path):
    deterministic = ServedPolicy(_tiny_checkpoint(tmp_path, **{"eval.noise_scale": 0.0}), max_batch=1)
    assert deterministic.noise_scale == 0.0
    request = [deterministic.validate(deterministic.example_request())]
    # the server's key advances every call: fresh noise, and none of it reaches the answer at scale 0
    np.testing.assert_array_equal(deterministic.infer(request), deterministic.infer(request))
    sampled = ServedPolicy(tmp_path, max_batch=1, noise_scale=1.0)
    assert np.abs(sampled.infer(request) - sampled.infer(request)).max() > 1e-4
    with pytest.raises(ValueError, match="noise_scale must be in"):
        ServedPolicy(tmp_path, max_batch=1, noise_scale=2.0)


def test_batched_inference_equals_one_at_a_time_in_range(policy):
    requests = [policy.validate(policy.example_request(seed=i)) for i in range(3)]
    out = policy.infer(requests)
    assert out.shape == (3, 4, 7) and out.dtype == np.float32
    bounds = policy.bundle.action_bounds
    m = np.asarray(bounds.mask, bool)  # the gripper is not normalized
    assert m.sum() == 6 and np.all(out[..., m] >= bounds.lo[m] - 1e-6) and np.all(out[..., m] <= bounds.hi[m] + 1e-6)
    # padding to the bucket does not change a request's answer (same key -> same noise)
    key = jax.random.key(5)
    policy._key = key
    a = policy.infer(requests[:1])
    policy._key = key
    b = policy.infer(requests[:1] * 3)
    np.testing.assert_allclose(a[0], b[0], atol=1e-5)


@pytest.fixture(scope="module")
def server(policy):
    srv, shutdown = _serving(policy, max_wait_ms=20.0)
    yield srv
    shutdown()


def test_protocol_round_trip_errors_and_health(server, policy):
    import urllib.request

    from mla_jax.serving.client import PolicyClient

    uri = f"ws://127.0.0.1:{server.port}"
    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=10) as r:
        assert r.status == 200
    with PolicyClient(uri) as client:
        assert client.metadata["action"]["shape"] == [4, 7]
        first = client.infer(policy.example_request())
        assert first["actions"].shape == (4, 7) and first["actions"].dtype == np.float32
        assert first["policy_timing"]["infer_ms"] > 0 and "prev_total_ms" not in first["server_timing"]
        second = client.infer(policy.example_request(seed=1))
        assert second["server_timing"]["prev_total_ms"] > 0
        batch = client.infer_batch([policy.example_request(seed=i) for i in range(3)])
        assert batch["actions"].shape == (3, 4, 7)
        bad = policy.example_request()
        bad["observation/state"] = np.zeros(3, np.float32)
        with pytest.raises(RuntimeError, match=r"observation/state: expected shape \[7\]"):
            client.infer(bad)
    # the server still serves: a text frame and a non-msgpack frame are refused the same way
    from websockets.sync.client import connect

    for frame, match in [("hello", "text frame"), (b"\xc1", "not a msgpack message")]:
        with connect(uri, compression=None) as ws:
            ws.recv()  # metadata
            ws.send(frame)
            assert match in ws.recv()
    with PolicyClient(uri) as client:
        assert client.infer(policy.example_request())["actions"].shape == (4, 7)


class EchoPolicy:
    """Answers each request with its own state repeated (so a misrouted answer is visible), slowly
    enough that concurrent requests pile up."""

    checkpoint = "echo"
    max_batch = 8

    def __init__(self):
        self.batch_sizes = []

    def metadata(self):
        return {"policy": "echo"}

    def validate(self, request):
        return {"observation/state": np.asarray(request["observation/state"], np.float32)}

    def infer(self, requests):
        self.batch_sizes.append(len(requests))
        threading.Event().wait(0.05)
        return np.stack([np.repeat(r["observation/state"][None], 2, 0) for r in requests])


def _serving(policy, **kwargs):
    from mla_jax.serving.server import PolicyServer

    srv = PolicyServer(policy, host="127.0.0.1", port=0, **kwargs)
    loop = asyncio.new_event_loop()
    ready, stop = asyncio.Event(), asyncio.Event()
    thread = threading.Thread(target=lambda: loop.run_until_complete(srv.serve(ready, stop)), daemon=True)
    thread.start()
    assert _wait(ready.is_set)
    return srv, lambda: (loop.call_soon_threadsafe(stop.set), thread.join(timeout=30))


def _wait(condition, seconds=30.0):
    for _ in range(int(seconds / 0.05)):
        if condition():
            return True
        threading.Event().wait(0.05)
    return condition()


@pytest.mark.parametrize("batching", [True, False])
def test_concurrent_clients_get_their_own_answers(batching):
    from mla_jax.serving.client import PolicyClient

    policy = EchoPolicy()
    srv, shutdown = _serving(policy, max_wait_ms=30.0, batching=batching)
    try:
        results = [None] * 8

        def worker(i):
            with PolicyClient(f"ws://127.0.0.1:{srv.port}") as client:
                for j in range(3):
                    state = np.full(7, 10 * i + j, np.float32)
                    results[i] = (results[i] or []) + [client.infer({"observation/state": state})["actions"]]

        threads = [threading.Thread(target=worker, args=(i,)) for i in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        for i in range(8):
            for j in range(3):
                np.testing.assert_array_equal(results[i][j], np.full((2, 7), 10 * i + j, np.float32))
        assert sum(policy.batch_sizes) == 24
        if batching:
            assert max(policy.batch_sizes) > 1 and len(policy.batch_sizes) < 24
        else:
            assert set(policy.batch_sizes) == {1}
    finally:
        shutdown()


def test_a_lone_client_is_not_kept_waiting_for_a_batch():
    import time

    from mla_jax.serving.client import PolicyClient

    policy = EchoPolicy()
    srv, shutdown = _serving(policy, max_wait_ms=3000.0)  # a batch would wait up to 3 s for others
    try:
        with PolicyClient(f"ws://127.0.0.1:{srv.port}") as client:
            start = time.monotonic()
            for j in range(3):
                out = client.infer({"observation/state": np.full(7, j, np.float32)})["actions"]
                np.testing.assert_array_equal(out, np.full((2, 7), j, np.float32))
            # the only connection has submitted: its batch is complete at once
            assert time.monotonic() - start < 2.0
        assert policy.batch_sizes == [1, 1, 1]
    finally:
        shutdown()


_OPENPI_SCRIPT = """
import json, sys
import numpy as np
from openpi_client import websocket_client_policy as wcp
uri, obs_path = sys.argv[1], sys.argv[2]
good = dict(np.load(obs_path))
good = {k.replace("__", "/"): (str(v) if v.dtype.kind == "U" else v) for k, v in good.items()}
client = wcp.WebsocketClientPolicy(uri)
meta = client.get_server_metadata()
out = client.infer(good)
result = {"meta_shape": meta["action"]["shape"], "shape": list(out["actions"].shape),
          "dtype": str(out["actions"].dtype), "infer_ms": out["policy_timing"]["infer_ms"]}
bad = dict(good)
bad["observation/state"] = np.zeros(3, np.float32)
try:
    client.infer(bad)
    result["error"] = None
except RuntimeError as e:
    result["error"] = str(e)
again = wcp.WebsocketClientPolicy(uri).infer(good)  # the server still serves
result["again_shape"] = list(again["actions"].shape)
print("RESULT " + json.dumps(result))
"""


def _openpi_python():
    import os
    import pathlib

    venv = pathlib.Path(os.environ.get("MLA_JAX_OPENPI_VENV", pathlib.Path.home() / ".cache/mla_jax/openpi-client-venv"))
    return venv / "bin" / "python"


def test_unmodified_openpi_client_gets_actions_and_our_errors(server, policy, tmp_path):
    """openpi-client 0.1.2 from PyPI (numpy < 2, its own venv made by scripts/install.sh test)."""
    import json
    import subprocess

    python = _openpi_python()
    probe = subprocess.run([str(python), "-c", "import openpi_client"], capture_output=True) if python.exists() else None
    if probe is None or probe.returncode != 0:
        pytest.skip(f"no openpi-client venv at {python.parent.parent} (bash scripts/install.sh test makes it)")
    obs = {k.replace("/", "__"): v for k, v in policy.example_request().items()}
    np.savez(tmp_path / "obs.npz", **obs)
    script = tmp_path / "client.py"
    script.write_text(_OPENPI_SCRIPT)
    out = subprocess.run([str(python), str(script), f"ws://127.0.0.1:{server.port}", str(tmp_path / "obs.npz")],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.split("RESULT ", 1)[1])
    assert result["meta_shape"] == [4, 7] and result["shape"] == [4, 7] and result["dtype"] == "float32"
    assert result["infer_ms"] > 0
    assert "observation/state: expected shape [7]" in result["error"]
    assert result["again_shape"] == [4, 7]


@pytest.mark.slow  # compiles the fused evaluation and the client's rig loop: minutes on 2 CPUs
def test_remote_rig_client_scores_what_the_fused_evaluator_scores(checkpoint, tmp_path):
    """An untrained clean-chunk policy predicts exactly 0 (its last layer starts at zero), so its
    actions are deterministic: the remote client and the fused evaluator must see the same episodes."""
    import dataclasses

    import evaluate
    from mla_jax.evaluation import rollout
    from mla_jax.serving.client import PolicyClient
    from mla_jax.serving.rig_client import evaluate_remote
    from mla_jax.sim.env import make_env
    from mla_jax.sim.tasks import get_task

    policy = ServedPolicy(checkpoint, max_batch=2)
    policy.bundle = dataclasses.replace(policy.bundle, config=dataclasses.replace(
        policy.config, prediction_type="sample", clip_sample=True))
    policy._model = type(policy._model)(policy.config)
    srv, shutdown = _serving(policy, max_wait_ms=1.0)
    try:
        with PolicyClient(f"ws://127.0.0.1:{srv.port}") as client:
            remote, _ = evaluate_remote(client, "press_stamp", episodes=2, batch=2, max_steps=12)
    finally:
        shutdown()
    bundle = evaluate.load_bundle(checkpoint, "press_stamp")
    bundle = dataclasses.replace(bundle, config=policy.config)
    env = make_env(get_task("press_stamp"))
    controller = rollout.mla_policy_controller(bundle, env.instruction, 2)
    run = rollout.make_fused_evaluation(env, controller, 12)
    root = jax.random.fold_in(jax.random.PRNGKey(0), sum(map(ord, "press_stamp")))
    fused = run(jax.random.split(jax.random.fold_in(root, 0), 2), jax.random.fold_in(root, 10_000))
    assert remote.per_episode_success == np.asarray(fused.success).tolist()
    np.testing.assert_allclose(remote.per_episode_progress, np.asarray(fused.progress), atol=1e-4)
    assert remote.per_episode_length == np.asarray(fused.length).tolist()
