"""The episode viewer: rerun recordings of a dataset's and an evaluation's episode, read back."""
import numpy as np
import pytest

from mla_jax import viz
from mla_jax.data import synthetic
from mla_jax.data.errors import DataError

rerun_chunk = pytest.importorskip("rerun.chunk")  # installed with the test extras


def read_back(path) -> dict:
    """{entity path: {column: [values in step order]}} from a .rrd file (rerun's own reader)."""
    tables = {}
    for chunk in rerun_chunk.RrdReader(str(path)).stream():
        batch = chunk.to_record_batch()
        table = tables.setdefault(chunk.entity_path, {})
        for name in batch.schema.names:
            if name in ("rerun.controls.RowId", "log_time"):
                continue
            table.setdefault(name, []).extend(batch.column(name).to_pylist())
    for table in tables.values():  # chunks may arrive in any order: sort every column by step
        if "step" in table:
            order = np.argsort(table["step"], kind="stable")
            for name in table:
                table[name] = [table[name][i] for i in order]
    return tables


def test_a_dataset_episode_is_recorded_on_one_timeline(tmp_path):
    episodes = [synthetic.episode(num_frames=6 + i, image_size=16, num_points=32, seed=i, instruction=f"push {i}")
                for i in range(2)]
    data = synthetic.write_rig_dataset(tmp_path / "data", episodes=episodes, image_size=16, num_points=32)
    out = viz.record_dataset_episode(data, 1, tmp_path / "ep.rrd")
    got = read_back(out)
    want = episodes[1]
    assert got["/action/arm0/x"]["step"] == list(range(7))
    np.testing.assert_allclose(np.ravel(got["/action/arm0/x"]["Scalars:scalars"]), want["action"][:, 0], rtol=1e-6)
    np.testing.assert_allclose(np.ravel(got["/action/arm0/gripper"]["Scalars:scalars"]), want["action"][:, 6], rtol=1e-6)
    np.testing.assert_allclose(np.ravel(got["/state/arm0/z"]["Scalars:scalars"]), want["observation"]["state"][:, 2],
                               rtol=1e-6)
    np.testing.assert_allclose(np.ravel(got["/tactile/arm0/right_normal"]["Scalars:scalars"]),
                               want["observation"]["tactile"].reshape(7, -1, 12)[:, 0, 6], rtol=1e-6)
    assert len(got["/camera/image"]["Image:buffer"]) == 7
    first = np.ravel(np.asarray(got["/camera/image"]["Image:buffer"][0], np.uint8))
    np.testing.assert_array_equal(first, want["observation"]["image"][0].reshape(-1))
    points = np.asarray(got["/world/points"]["Points3D:positions"][3], np.float32)
    np.testing.assert_allclose(points, want["observation"]["point_cloud"][3], rtol=1e-6)
    assert got["/instruction"]["TextDocument:text"] == [["push 1"]]


def test_a_missing_episode_or_directory_is_named(tmp_path):
    data = synthetic.write_rig_dataset(tmp_path / "data", num_episodes=2, image_size=16, num_points=32)
    with pytest.raises(DataError, match=r"episode 5 does not exist \(the dataset holds 2\)"):
        viz.record_dataset_episode(data, 5, tmp_path / "x.rrd")
    with pytest.raises(DataError, match="no recorded episodes under episodes/"):
        viz.record_evaluation_episode(tmp_path, 0, tmp_path / "x.rrd")


def test_an_evaluation_episode_shows_commanded_and_executed_actions(tmp_path):
    import jax

    from mla_jax.sim.control import MAX_DELTA_POS
    from mla_jax.sim.env import make_env
    from mla_jax.sim.tasks import get_task

    env = make_env(get_task("press_stamp"))
    state = jax.jit(env.reset)(jax.random.PRNGKey(2))
    qpos = np.repeat(np.asarray(state.data.qpos)[None], 2, axis=0)
    tactile = np.zeros((2, 1, 12), np.float32)
    actions = np.zeros((2, 7), np.float32)
    actions[1, 0] = 4 * MAX_DELTA_POS  # beyond the rig's per-step limit: executed at the limit
    viz.save_evaluation_episode(tmp_path / viz.EPISODES_DIR / "press_stamp_00.npz", "press_stamp", qpos,
                                tactile, actions, success=False)
    out = viz.main([str(tmp_path), "--episode", "0", "--size", "32", "--out", str(tmp_path / "e.rrd")])
    assert out == 0
    got = read_back(tmp_path / "e.rrd")
    np.testing.assert_allclose(np.ravel(got["/action/commanded/arm0/x"]["Scalars:scalars"]), [0, 4 * MAX_DELTA_POS])
    np.testing.assert_allclose(np.ravel(got["/action/executed/arm0/x"]["Scalars:scalars"]), [0, MAX_DELTA_POS],
                               rtol=1e-6)
    assert got["/camera/image"]["Image:format"][0][0]["height"] == 32
    # the stamp and the paper lie in the point cloud, above the table
    points = np.asarray(got["/world/points"]["Points3D:positions"][0], np.float32)
    assert len(points) > 20 and np.all(points[:, 2] > 0.0)
    assert got["/outcome"]["TextDocument:text"] == [["failure"]]


def test_a_probed_evaluation_episode_is_drawn_with_its_episode_model(tmp_path):
    """A colour probe's episode, saved with its task events and probe, renders in the viewer with
    the colours the policy's camera saw, not the scene's."""
    import jax

    from mla_jax.sim import probes
    from mla_jax.sim.env import make_env
    from mla_jax.sim.tasks import get_task

    env = make_env(probes.probe_task(get_task("press_stamp"), "colour"))
    state = jax.jit(env.reset)(jax.random.PRNGKey(1))
    seen = np.asarray(jax.jit(env.observe)(state).image)  # the policy's 64 x 64 camera
    info = jax.tree_util.tree_map(lambda x: np.asarray(x)[None], state.info)
    viz.save_evaluation_episode(tmp_path / viz.EPISODES_DIR / "press_stamp_00.npz", "press_stamp",
                                np.asarray(state.data.qpos)[None], np.zeros((1, 1, 12), np.float32),
                                np.zeros((1, 7), np.float32), success=False, info=info, probe="colour")
    out = tmp_path / "e.rrd"
    assert viz.main([str(tmp_path), "--episode", "0", "--size", str(seen.shape[0]), "--out", str(out)]) == 0
    image = read_back(out)["/camera/image"]
    pixels = np.frombuffer(bytes(image["Image:buffer"][0][0]), np.uint8).reshape(seen.shape)
    assert np.mean(pixels != seen) < 1e-3
