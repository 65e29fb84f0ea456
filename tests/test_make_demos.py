"""make_demos: scripted demonstrations rolled in a batch, written as RLDS and read back with TFDS."""
import numpy as np
import pytest

from mla_jax.sim import env as env_lib, make_demos
from mla_jax.sim.tasks import get_task

# Same batch and horizon as tests/test_sim_tasks.py (one compiled rollout for both files).
BATCH = 2


def test_two_lift_fragile_demos_round_trip(tmp_path):
    import tensorflow_datasets as tfds

    summary = make_demos.generate_demos("lift_fragile", 2, tmp_path, batch_size=BATCH, seed=0, max_attempts=8,
                                        progress=False)
    assert summary["num_episodes"] == 2
    assert summary["num_attempted"] >= summary["num_episodes"] + summary["num_failed"]
    path = tmp_path / "mla_rig_lift_fragile" / "1.0.0"
    assert summary["path"] == str(path)
    builder = tfds.builder_from_directory(str(path))
    meta = builder.info.metadata
    rig = env_lib.make_env(get_task("lift_fragile"))
    assert meta["task"] == "lift_fragile" and meta["num_episodes"] == 2
    assert meta["control_dt"] == pytest.approx(rig.control_dt) and meta["image_hw"] == [64, 64]
    assert meta["episodes_attempted"] == summary["num_attempted"] and meta["wrist_image_present"] is False
    episodes = list(tfds.as_numpy(builder.as_dataset(split="train")))
    assert len(episodes) == 2
    seeds = []
    for ep in episodes:
        md = ep["episode_metadata"]
        assert md["task"] == b"lift_fragile" and bool(md["success"]) and md["num_arms"] == 1
        seeds.append(int(md["seed"]))
        steps = list(ep["steps"])
        assert 20 < len(steps) <= 80
        first, last = steps[0], steps[-1]
        assert first["is_first"] and not first["is_last"] and last["is_last"] and last["is_terminal"]
        assert last["reward"] == 1.0 and sum(float(s["reward"]) for s in steps) == 1.0
        obs = first["observation"]
        assert obs["image"].shape == (64, 64, 3) and obs["image"].dtype == np.uint8
        assert obs["depth"].shape == (64, 64) and obs["point_cloud"].shape == (1024, 3)
        assert obs["tactile"].shape == (1, 12) and obs["state"].shape == (7,) and obs["joint_pos"].shape == (9,)
        assert first["language_instruction"] == b"gently lift the fragile box"
        # The scene is visible: some pixels differ from the background, depth has hits in range.
        assert obs["image"].std() > 5 and 0.3 < obs["depth"].max() < 3.0
        # The gripper starts open and is closed on the box at the end.
        assert obs["state"][6] > 0.9 and last["observation"]["state"][6] < 0.8
        # Actions are the applied (clipped) deltas: the state moves by about the commanded delta.
        acts = np.stack([s["action"] for s in steps])
        states = np.stack([s["observation"]["state"] for s in steps])
        assert np.abs(acts[:, :3]).max() <= 0.05 + 1e-6
        moved = np.linalg.norm(states[1:, :3] - states[:-1, :3], axis=1)
        commanded = np.linalg.norm(acts[:-1, :3], axis=1)
        big = commanded > 0.01
        assert big.any() and np.median(moved[big] / commanded[big]) > 0.3
        # Grasping shows up in the tactile signal.
        assert max(float(s["observation"]["tactile"][0, 0]) for s in steps) > 1.0
    assert seeds == sorted(seeds) and len(set(seeds)) == 2
    # what evaluate.py --demo-resets reads: the same seeds, in stored order
    assert make_demos.dataset_seeds(path).tolist() == seeds
    assert make_demos.dataset_seeds(path, task="lift_fragile").tolist() == seeds
    with pytest.raises(ValueError, match="holds 'lift_fragile' episodes, not 'press_stamp'"):
        make_demos.dataset_seeds(path, task="press_stamp")
    with pytest.raises(FileNotFoundError, match="no dataset_info.json"):
        make_demos.dataset_seeds(tmp_path)


def test_cli_rejects_unknown_task(capsys):
    with pytest.raises(SystemExit):
        make_demos.main(["--task", "nope", "--episodes", "1", "--out", "/tmp/unused"])
    assert "invalid choice" in capsys.readouterr().err


def test_episode_seeds_are_reproducible():
    np.testing.assert_array_equal(make_demos.episode_seeds(3, 4, 2), [3_000_004, 3_000_005])


@pytest.mark.slow
def test_wrist_camera_demos_record_the_hand_view(tmp_path):
    import tensorflow_datasets as tfds

    make_demos.main(["--task", "press_stamp", "--episodes", "1", "--out", str(tmp_path), "--batch", "2",
                     "--wrist-camera", "--no-progress"])
    builder = tfds.builder_from_directory(str(tmp_path / "mla_rig_press_stamp" / "1.0.0"))
    assert builder.info.metadata["wrist_image_present"] is True
    (ep,) = list(tfds.as_numpy(builder.as_dataset(split="train")))
    wrist = np.stack([s["observation"]["wrist_image"] for s in ep["steps"]])
    main = np.stack([s["observation"]["image"] for s in ep["steps"]])
    assert wrist.shape == main.shape and wrist.std() > 5  # a rendered view, not the zeros of no camera
    assert np.abs(wrist.astype(int) - main.astype(int)).mean() > 10  # and another one than the main camera's
