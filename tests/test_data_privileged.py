"""Privileged state: the rig's recorded object poses appended to the robot state, in training and evaluation."""
import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from mla_jax.data import DataConfig, DataError, DatasetConfig, dataset_statistics, make_dataset, synthetic
from mla_jax.data.normalization import Bounds, normalize
from mla_jax.evaluation.rollout import rig_to_model_observation
from mla_jax.model.config import mla_config
from mla_jax.sim.rlds_writer import write_rlds_dataset
from mla_jax.tokenizers import TextTokenizer

FRAMES, OBJECTS = 12, 2


def _pose(t, seed):
    """A recognisable pose per frame: object o's x = seed + t / 100 + o."""
    pose = np.zeros((OBJECTS, 7), np.float32)
    pose[:, 0] = seed + t / 100.0 + np.arange(OBJECTS)
    pose[:, 3] = 1.0  # identity quaternion
    return pose.reshape(-1)


def _write(root, with_pose: bool):
    episodes = []
    for seed in range(3):
        ep = synthetic.episode(FRAMES, image_size=16, num_points=32, seed=seed)
        if with_pose:
            ep["observation"]["object_pose"] = np.stack([_pose(t, seed) for t in range(FRAMES)])
        episodes.append(ep)
    return write_rlds_dataset(episodes, root, "mla_rig_push", image_hw=(16, 16), num_points=32,
                              num_objects=OBJECTS if with_pose else 0)


def _batch(path, tmp_path):
    cfg = DataConfig(datasets=(DatasetConfig("mla_rig_push", str(path), action_source="recorded", anchors="all"),),
                     stats_cache_dir=str(tmp_path / "stats"), privileged_state=True)
    stats = dataset_statistics(cfg)["mla_rig_push"]
    it = make_dataset(cfg, split="train", batch_size=FRAMES * 3, seed=0, text_tokenizer=TextTokenizer.byte_level(),
                      image_size=16, num_points=32, num_arms=1, action_horizon=2, state_dim=7 + 7 * OBJECTS,
                      stage="sft", shuffle=False, repeat=False)
    return next(iter(it)), stats


def test_object_poses_follow_the_state_normalized_with_its_bounds(tmp_path):
    batch, stats = _batch(_write(tmp_path / "data", True), tmp_path)
    state = np.asarray(batch.observation.state)
    assert state.shape == (3 * FRAMES, 21) and stats.state.q01.shape == (21,)
    # frames in order: episode seed, frame t
    raw = np.stack([_pose(t, s) for s in range(3) for t in range(FRAMES)])
    sub = Bounds(**{k: np.asarray(v)[7:] for k, v in dataclasses.asdict(stats.state).items()})
    np.testing.assert_allclose(state[:, 7:], normalize(raw, sub), atol=1e-5)
    assert stats.state.q99[7] > stats.state.q01[7]  # the object x varies across episodes


def test_object_positions_as_a_training_target(tmp_path):
    """config.object_positions: the state stays the robot's, Batch.object_position carries each
    object's xyz in the units of the normalized end-effector xyz."""
    path = _write(tmp_path / "data", True)
    cfg = DataConfig(datasets=(DatasetConfig("mla_rig_push", str(path), action_source="recorded", anchors="all"),),
                     stats_cache_dir=str(tmp_path / "stats"), object_positions=True)
    stats = dataset_statistics(cfg)["mla_rig_push"]
    batch = next(iter(make_dataset(cfg, split="train", batch_size=FRAMES * 3, seed=0,
                                   text_tokenizer=TextTokenizer.byte_level(), image_size=16, num_points=32, num_arms=1,
                                   action_horizon=2, stage="sft", shuffle=False, repeat=False)))
    assert batch.observation.state.shape == (3 * FRAMES, 7)
    target = np.asarray(batch.object_position)
    assert target.shape == (3 * FRAMES, OBJECTS, 3)
    raw = np.stack([_pose(t, s) for s in range(3) for t in range(FRAMES)]).reshape(-1, OBJECTS, 7)[..., :3]
    lo, hi = stats.state.lo[:3], stats.state.hi[:3]
    np.testing.assert_allclose(target, 2 * (raw - lo) / (hi - lo) - 1, rtol=1e-5, atol=1e-5)


def test_a_dataset_without_object_poses_is_refused_by_key(tmp_path):
    with pytest.raises(DataError, match="observation/object_pose"):
        _batch(_write(tmp_path / "data", False), tmp_path)


def test_the_evaluator_appends_the_same_poses():
    from test_evaluation_adapter import _rig_batch

    cfg = mla_config("tiny", state_dim=21)
    rig = _rig_batch(np.random.default_rng(0))
    rig = rig.replace(object_pose=jnp.asarray(np.stack([_pose(3, 0), _pose(4, 1)])))
    bounds = Bounds.from_samples(np.random.default_rng(1).uniform(-1, 3, (50, 21)))
    tokens = jnp.zeros((2, cfg.max_text_len), jnp.int32)
    mask = jnp.ones((2, cfg.max_text_len), bool)
    obs = rig_to_model_observation(rig, tokens, mask, cfg, bounds, privileged_state=True)
    want = normalize(np.concatenate([np.asarray(rig.state), np.asarray(rig.object_pose)], -1), bounds)
    np.testing.assert_allclose(np.asarray(obs.state), want, atol=1e-6)
