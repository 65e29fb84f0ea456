"""Fault injection: damaged checkpoints, changed configs and user errors at the command line.

Each test is a row of the README's fault table: it damages something the way a crash, a full disk
or a user would, and checks what happens and that nothing is lost.
"""
import dataclasses
import logging
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from mla_jax.training import checkpoints
from test_training import run, tiny_config

REPO = pathlib.Path(__file__).resolve().parents[1]


def _truncate_largest(item_dir: pathlib.Path, size: int = 1000) -> pathlib.Path:
    """Cuts the largest array file of one checkpoint item (params, train, ema) to ``size`` bytes."""
    files = [p for p in item_dir.rglob("*") if p.is_file() and "/d/" in str(p)]
    target = max(files, key=lambda p: p.stat().st_size)
    assert target.stat().st_size > size
    os.truncate(target, size)
    return target


def test_truncated_latest_checkpoint_resumes_from_the_previous_step(tmp_path, caplog):
    full = run(tiny_config("pretrain", tmp_path / "full", steps=6))
    part = run(tiny_config("pretrain", tmp_path / "part", steps=6), stop_after=4)  # checkpoints 2 and 4
    assert part["step"] == 4
    _truncate_largest(tmp_path / "part" / "checkpoints" / "4" / "train")
    with caplog.at_level(logging.WARNING, logger="mla_jax.training.checkpoints"):
        rest = run(tiny_config("pretrain", tmp_path / "part", steps=6))
    assert "checkpoint step 4" in caplog.text and "cannot be restored" in caplog.text
    assert "OUT_OF_RANGE" in caplog.text or "Error reading" in caplog.text  # the precise cause, not a wrapper
    # it went back to step 2 and redid steps 3..6 exactly as the uninterrupted run did
    assert rest["step"] == 6 and len(rest["history"]) == 4
    np.testing.assert_allclose(rest["history"], full["history"][2:], rtol=1e-6)
    # the damaged step is kept for inspection, out of the manager's way, with the reason
    aside = tmp_path / "part" / checkpoints.CORRUPT_DIR / "4"
    assert (aside / "train").is_dir() and "Error reading" in (aside / "WHY.txt").read_text()
    assert sorted(int(p.name) for p in (tmp_path / "part" / "checkpoints").iterdir() if p.name.isdigit()) == [2, 4, 6]


def test_no_readable_checkpoint_is_an_error_that_moves_nothing(tmp_path):
    run(tiny_config("pretrain", tmp_path, steps=2))
    _truncate_largest(tmp_path / "checkpoints" / "2" / "params")
    with pytest.raises(checkpoints.CheckpointError, match=r"no checkpoint in .* restores: step 2: "):
        run(tiny_config("pretrain", tmp_path, steps=4))
    assert (tmp_path / "checkpoints" / "2" / "params").is_dir()
    assert not (tmp_path / checkpoints.CORRUPT_DIR).exists()


def test_changed_config_names_the_parameter_and_keeps_the_checkpoints(tmp_path):
    run(tiny_config("pretrain", tmp_path, steps=2))
    with pytest.raises(checkpoints.CheckpointMismatchError,
                       match=r"params/policy/final/kernel: checkpoint \(64, 7\), model \(64, 14\)"):
        run(tiny_config("pretrain", tmp_path, steps=4, **{"model.num_arms": 2}))
    assert (tmp_path / "checkpoints" / "2" / "params").is_dir()
    assert not (tmp_path / checkpoints.CORRUPT_DIR).exists()


@pytest.mark.parametrize("item", ["params", "meta"])
def test_inference_reader_names_the_unreadable_item(tmp_path, item):
    run(tiny_config("pretrain", tmp_path, steps=2))
    step_dir = tmp_path / "checkpoints" / "2"
    if item == "meta":
        (step_dir / "meta" / "metadata").write_text('{"model_config": {')  # cut mid-write
    else:
        _truncate_largest(step_dir / "params")
    with pytest.raises(checkpoints.CheckpointError, match=rf"checkpoint {step_dir}: cannot read item '{item}'"):
        checkpoints.load_policy_checkpoint(tmp_path)


def _cli(args, timeout=300):
    return subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout)


def test_cli_user_errors_are_one_line_and_exit_2(tmp_path):
    missing = tmp_path / "nowhere"
    out = _cli(["evaluate.py", "--checkpoint", str(missing), "--tasks", "press_stamp"])
    assert out.returncode == 2, out.stderr
    last = out.stderr.strip().splitlines()[-1]
    assert last == f"error: checkpoint path {missing} does not exist" and "Traceback" not in out.stderr
    out = _cli(["train.py", "--config", "configs/sft.py", "--config.model.preset=huge",
                f"--config.workdir={tmp_path / 'w'}", "--config.data.synthetic=True"])
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert out.stderr.strip().splitlines()[-1].startswith("error: unknown MLA preset 'huge'")


# ------------------------------------------------------------------------------------- datasets

def _small_dataset(tmp_path, episodes=6, steps=3):
    from mla_jax.sim import rlds_writer
    from test_rlds_writer import HW, N_POINTS, _episode

    rng = np.random.default_rng(0)
    return rlds_writer.write_rlds_dataset([_episode(rng, steps, seed=i) for i in range(episodes)], tmp_path,
                                          "mla_rig_press_stamp", image_hw=HW, num_points=N_POINTS)


def _shard(path):
    (shard,) = sorted(path.glob("*.tfrecord-*"))
    return shard


def test_truncated_shard_is_found_before_reading(tmp_path):
    from mla_jax.data import reader
    from mla_jax.data.errors import DataError

    path = _small_dataset(tmp_path)
    shard = _shard(path)
    os.truncate(shard, shard.stat().st_size - 1)
    with pytest.raises(DataError, match=r"dataset 'mla_rig_press_stamp'.*split 'train'.*truncated"):
        reader.open_builder(str(path), "mla_rig_press_stamp")
    shard.unlink()
    with pytest.raises(DataError, match=r"missing shard file\(s\) \['mla_rig_press_stamp-train.tfrecord-00000"):
        reader.open_builder(str(path), "mla_rig_press_stamp")


def test_corrupted_record_names_the_dataset_and_the_episodes_read(tmp_path):
    from mla_jax.data import reader
    from mla_jax.data.errors import DataError

    path = _small_dataset(tmp_path)
    shard = _shard(path)
    data = bytearray(shard.read_bytes())
    data[len(data) * 2 // 3] ^= 0xFF  # one flipped byte inside a record: same size, bad checksum
    shard.write_bytes(bytes(data))
    ds = reader.episode_dataset(reader.open_builder(str(path), "mla_rig_press_stamp"), "train", keys=["action"],
                                seed=0, shuffle=False)
    with pytest.raises(DataError, match=r"dataset 'mla_rig_press_stamp'\] corrupted TFRecord data after [1-5] "):
        list(reader.numpy_episodes(ds, dataset="mla_rig_press_stamp"))


def test_damaged_statistics_cache_is_recomputed(tmp_path, caplog):
    from mla_jax.data import normalization

    bounds = normalization.Bounds.from_samples(np.arange(12.0).reshape(6, 2))
    stats = normalization.DatasetStatistics(action=bounds, state=bounds, num_transitions=6, num_episodes=1,
                                            cache_key="k1")
    path = normalization.write_cached(tmp_path, "d", stats)
    assert normalization.read_cached(tmp_path, "d", "k1").action.q99.tolist() == bounds.q99.tolist()
    path.write_text(path.read_text()[:40])  # cut mid-write by something other than us
    with caplog.at_level(logging.WARNING, logger="mla_jax.data.normalization"):
        assert normalization.read_cached(tmp_path, "d", "k1") is None
    assert "unreadable" in caplog.text


def test_a_killed_writers_temporary_folder_is_removed_by_the_next_write(tmp_path):

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = tmp_path / f".mla_rig_press_stamp.tmp-{int(dead.stdout)}-abc"
    live = tmp_path / f".mla_rig_press_stamp.tmp-{os.getpid()}-def"  # a writer still running: kept
    for d in (stale, live):
        (d / "mla_rig_press_stamp" / "1.0.0").mkdir(parents=True)
    path = _small_dataset(tmp_path, episodes=1)
    assert not stale.exists() and live.is_dir() and (path / "dataset_info.json").is_file()


# ------------------------------------------------------------------------------------- runs

def test_a_save_killed_midway_is_ignored_and_the_run_resumes(tmp_path):
    """kill -9 during an async save leaves orbax's uncommitted temporary folder: never listed."""
    full = run(tiny_config("pretrain", tmp_path / "full", steps=6))
    run(tiny_config("pretrain", tmp_path / "part", steps=6), stop_after=4)
    ckpts = tmp_path / "part" / "checkpoints"
    half = ckpts / "4.orbax-checkpoint-tmp-1234567890"
    (ckpts / "4").rename(half)  # what a save of step 4 killed before its commit looks like
    for marker in half.rglob("commit_success.txt"):
        marker.unlink()
    rest = run(tiny_config("pretrain", tmp_path / "part", steps=6))
    np.testing.assert_allclose(rest["history"], full["history"][2:], rtol=1e-6)  # resumed at 2


def test_disk_full_during_a_save_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    full = run(tiny_config("pretrain", tmp_path / "full", steps=6))
    real_save = checkpoints.Checkpointer.save

    def save_until_the_disk_fills(self, step, *args, **kwargs):
        if step >= 4:
            raise OSError(28, "No space left on device")
        return real_save(self, step, *args, **kwargs)

    monkeypatch.setattr(checkpoints.Checkpointer, "save", save_until_the_disk_fills)
    with pytest.raises(OSError, match="No space left"):
        run(tiny_config("pretrain", tmp_path / "part", steps=6))
    monkeypatch.setattr(checkpoints.Checkpointer, "save", real_save)
    rest = run(tiny_config("pretrain", tmp_path / "part", steps=6))  # space freed: resume at 2
    np.testing.assert_allclose(rest["history"], full["history"][2:], rtol=1e-6)


def test_skip_bad_episodes_leaves_them_out_and_counts_them(tmp_path, caplog):
    import logging

    from mla_jax.data import DataConfig, DatasetConfig, dataset_statistics, make_dataset
    from mla_jax.data.errors import DataError
    from mla_jax.sim import rlds_writer
    from mla_jax.tokenizers.text import TextTokenizer
    from test_rlds_writer import HW, N_POINTS, _episode

    import tensorflow as tf

    rng = np.random.default_rng(0)
    episodes = [_episode(rng, 3, seed=i) for i in range(4)]
    path = rlds_writer.write_rlds_dataset(episodes, tmp_path, "mla_rig_press_stamp", image_hw=HW, num_points=N_POINTS)
    # as another writer might have stored it (ours refuses NaN): record 1, step 2, a NaN action
    shard = _shard(path)
    records = [r.numpy() for r in tf.data.TFRecordDataset(str(shard))]
    example = tf.train.Example.FromString(records[1])
    example.features.feature["steps/action"].float_list.value[2 * 7] = float("nan")
    records[1] = example.SerializeToString()
    with tf.io.TFRecordWriter(str(shard)) as writer:  # same sizes, so the shard check passes
        for r in records:
            writer.write(r)

    def config(skip):
        ds = DatasetConfig(name="mla_rig_press_stamp", path=str(path), action_source="recorded", anchors="all")
        return DataConfig(datasets=(ds,), max_text_len=32, shuffle_buffer=0, stats_cache_dir=str(tmp_path / "stats"),
                          skip_bad_episodes=skip)

    def samples(cfg, statistics=None):
        it = make_dataset(cfg, split="train", batch_size=1, seed=0, text_tokenizer=TextTokenizer.byte_level(),
                          image_size=8, num_points=N_POINTS, num_arms=1, action_horizon=1, stage="sft",
                          shuffle=False, repeat=False, statistics=statistics)
        return [b.actions for b in it]

    with pytest.raises(DataError, match=r"episode '[^']*__1'.*step 2.*key 'action'.*non-finite"):
        dataset_statistics(config(False))
    with caplog.at_level(logging.WARNING, logger="mla_jax.data.pipeline"):
        stats = dataset_statistics(config(True))
        assert stats["mla_rig_press_stamp"].num_episodes == 3
        got = samples(config(True))
    assert len(got) == 3 * 3 and all(np.isfinite(a).all() for a in got)  # 3 good episodes x 3 steps
    assert sum("skipped bad episode 1 of dataset 'mla_rig_press_stamp'" in r.getMessage() for r in caplog.records) == 2
    with pytest.raises(DataError, match="non-finite"):  # without the option the samples stop at it too
        samples(config(False), statistics=stats)
    # a dataset with nothing usable left is an error that names it, not an empty run
    records = [r.numpy() for r in tf.data.TFRecordDataset(str(shard))]
    with tf.io.TFRecordWriter(str(shard)) as writer:
        for r in records:
            example = tf.train.Example.FromString(r)
            example.features.feature["steps/action"].float_list.value[0] = float("inf")
            writer.write(example.SerializeToString())
    with pytest.raises(DataError, match=r"\[dataset 'mla_rig_press_stamp'\] no actions in split 'train'"):
        dataset_statistics(dataclasses.replace(config(True), stats_cache_dir=str(tmp_path / "stats2")))
