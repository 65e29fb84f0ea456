"""make_dataset end to end on tiny synthetic rig datasets (and the Bridge V2 sample when present)."""
import numpy as np
import pytest
import tensorflow_datasets as tfds

from conftest import SHARED
from mla_jax.data import (DataConfig, DataError, DatasetConfig, dataset_statistics, make_dataset, mixture_config,
                          synthetic)
from mla_jax.data.pointcloud import resize_intrinsics
from mla_jax.sim.rlds_writer import episode_to_example, observation_layout, rlds_features
from mla_jax.tokenizers import TextTokenizer

FRAMES, IMG, PTS = 16, 16, 64
# synthetic episodes: stop at 5, close command at 10, the pads feel the grip at 11, last 15; the rig
# datasets' default 'rig' rule keeps the contact keyframe 11 (min_gap merges 10 into it)
ANCHORS = {0: 5, 5: 11, 11: 15}
TOKENIZER = TextTokenizer.byte_level()
BRIDGE = SHARED / "data" / "bridge_dataset" / "1.0.0"


@pytest.fixture(scope="module")
def rig_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("rig")
    return synthetic.write_rig_dataset(root, "push", num_episodes=4, image_size=IMG, num_points=PTS,
                                       num_frames=FRAMES)


def _config(path, tmp_path, name="mla_rig_push", **kw):
    return DataConfig(datasets=(DatasetConfig(name, str(path)),), stats_cache_dir=str(tmp_path / "stats"), **kw)


def _batches(cfg, stage="post", *, limit=None, **kw):
    args = dict(split="train", batch_size=4, seed=0, text_tokenizer=TOKENIZER, image_size=24, num_points=32,
                num_arms=1, action_horizon=2, stage=stage, process_index=0, process_count=1, shuffle=False,
                repeat=False)
    args.update(kw)
    out = []
    for b in make_dataset(cfg, **args):
        out.append(b)
        if limit is not None and len(out) >= limit:
            break
    return out


def _frame_and_seed(color):
    for seed in range(4):
        for t in range(FRAMES):
            if synthetic.frame_color(t, seed) == color:
                return t, seed
    raise AssertionError(f"colour {color} is no synthetic frame")


def _colors(images):
    return [int(round(c)) for c in images[:, 0, 0, 0] * 255]


def test_post_batches_align_targets_with_next_keyframe(rig_dir, tmp_path):
    batches = _batches(_config(rig_dir, tmp_path))
    assert len(batches) == 3  # 4 episodes x 3 keyframe anchors, batch 4
    seen = set()
    k, _ = synthetic.camera(IMG)
    box = synthetic.box_mask(IMG)
    for b in batches:
        o, f = b.observation, b.future
        assert o.image.shape == (4, 24, 24, 3) and o.image.dtype == np.float32
        assert o.point_cloud.shape == (4, 32, 3) and o.tactile.shape == (4, 1, 12) and o.state.shape == (4, 7)
        assert b.actions.shape == (4, 2, 7) and b.action_mask.shape == (4, 2)
        assert f.image.shape == (4, 24, 24, 3) and f.foreground.shape == (4, 24, 24) and f.foreground.dtype == bool
        assert o.point_cloud_present.all() and o.tactile_present.all() and o.state_present.all() and f.present.all()
        assert np.abs(b.actions[..., :6]).max() <= 1.0
        np.testing.assert_allclose(o.intrinsics[0], resize_intrinsics(k, (IMG, IMG), (24, 24)), rtol=1e-6)
        for i, (c_now, c_next) in enumerate(zip(_colors(o.image), _colors(f.image))):
            t, seed = _frame_and_seed(c_now)
            assert t in ANCHORS, f"anchor frame {t} is not 0 or a keyframe"
            assert c_next == synthetic.frame_color(ANCHORS[t], seed), "future image is not the next keyframe"
            seen.add((t, seed))
            # gripper target: open until the close command (keyframe 11 has it)
            assert b.actions[i, 0, 6] == (1.0 if ANCHORS[t] == 5 else 0.0)
            # the chunk's second action exists unless the first already reaches the last keyframe
            assert b.action_mask[i, 1] == (ANCHORS[t] != 15)
            # foreground: the box, resized by nearest neighbour
            np.testing.assert_array_equal(f.foreground[i], box[np.arange(24) * IMG // 24][:, np.arange(24) * IMG // 24])
        tokens = o.text_tokens[0][o.text_mask[0]]
        assert "push episode" in TOKENIZER.decode(tokens)
    assert seen == {(t, s) for t in ANCHORS for s in range(4)}


def test_pretrain_masks_point_cloud_and_tactile(rig_dir, tmp_path):
    (b,) = _batches(_config(rig_dir, tmp_path), stage="pretrain", limit=1)
    o = b.observation
    assert b.future is None
    assert not o.point_cloud_present.any() and not o.tactile_present.any()
    assert np.all(o.point_cloud == 0) and np.all(o.tactile == 0)
    assert o.image_present.all() and o.state_present.all()


def test_statistics_are_cached_and_match_keyframe_deltas(rig_dir, tmp_path):
    cfg = _config(rig_dir, tmp_path)
    stats = dataset_statistics(cfg)["mla_rig_push"]
    files = list((tmp_path / "stats").glob("mla_rig_push_*.json"))
    assert len(files) == 1 and stats.num_episodes == 4 and stats.num_transitions == 12
    # x deltas between keyframes (4 full moving frames of 0.01 * speed(seed), speeds 1, 1.25, 1.5, 1.75,
    # and a short arrival step)
    xs = []
    for seed in range(4):
        state = synthetic.episode(FRAMES, image_size=IMG, num_points=PTS, seed=seed)["observation"]["state"]
        xs += [state[b, 0] - state[a, 0] for a, b in ANCHORS.items()]
    np.testing.assert_allclose(stats.action.q01[0], np.quantile(xs, 0.01), rtol=1e-4)
    np.testing.assert_allclose(stats.action.q99[0], np.quantile(xs, 0.99), rtol=1e-4)
    assert dataset_statistics(cfg)["mla_rig_push"].cache_key == stats.cache_key
    # the rig's scripted actions have no outliers: they normalize over [min, max] (nothing clipped) ...
    np.testing.assert_allclose([stats.action.low[0], stats.action.high[0]], [min(xs), max(xs)], rtol=1e-4)
    # ... unless the config asks for the paper's [q01, q99]
    quant = dataset_statistics(_config(rig_dir, tmp_path, action_bounds="quantile"))["mla_rig_push"]
    assert quant.cache_key != stats.cache_key
    np.testing.assert_allclose([quant.action.low[0], quant.action.high[0]], [np.quantile(xs, 0.01), np.quantile(xs, 0.99)],
                               rtol=1e-4)
    with pytest.raises(ValueError, match="action_bounds"):
        _config(rig_dir, tmp_path, action_bounds="percentile")


def test_statistics_recomputed_when_dataset_regenerated_at_same_path(tmp_path):
    """The cache is keyed on the dataset files too: new demos at the same path get new statistics."""
    from mla_jax.data.normalization import dataset_fingerprint
    from mla_jax.sim.rlds_writer import write_rlds_dataset

    root = tmp_path / "data"
    path = synthetic.write_rig_dataset(root, "regen", num_episodes=2, image_size=IMG, num_points=PTS,
                                       num_frames=FRAMES)
    cfg = _config(path, tmp_path, name="mla_rig_regen")
    first = dataset_statistics(cfg)["mla_rig_regen"]
    assert first.num_episodes == 2 and dataset_statistics(cfg)["mla_rig_regen"].cache_key == first.cache_key
    # Regenerate at the same path with other episodes (faster, more of them): same path, version, transform.
    eps = [synthetic.episode(FRAMES, image_size=IMG, num_points=PTS, seed=10 + i, instruction="regen")
           for i in range(3)]
    for ep in eps:
        ep["observation"]["state"][:, 0] *= 3.0
        ep["action"][:, 0] *= 3.0
    assert write_rlds_dataset(eps, root, "mla_rig_regen", image_hw=(IMG, IMG), num_points=PTS, overwrite=True) == path
    second = dataset_statistics(cfg)["mla_rig_regen"]
    assert second.cache_key != first.cache_key and second.num_episodes == 3
    assert not np.allclose(second.action.q99, first.action.q99)
    assert len(list((tmp_path / "stats").glob("mla_rig_regen_*.json"))) == 2
    # The fingerprint sees a shard rewritten in place with the same size (only its mtime moves).
    fp = dataset_fingerprint(path)
    shard = sorted(path.glob("*.tfrecord*"))[0]
    st = shard.stat()
    import os
    os.utime(shard, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    assert dataset_fingerprint(path) != fp
    assert dataset_fingerprint(tmp_path / "missing") == ""


def test_state_bounds_hold_every_frame_inside_and_match_the_evaluator(rig_dir, tmp_path):
    """State bounds: min/max over every frame + margin; samples and rig_to_model_observation agree."""
    import jax.numpy as jnp

    from mla_jax.data.normalization import MIN_RANGE, STATE_MARGIN, normalize
    from mla_jax.evaluation.rollout import rig_to_model_observation
    from mla_jax.model.config import mla_config
    from mla_jax.sim.env import RigObservation

    stats = dataset_statistics(_config(rig_dir, tmp_path))["mla_rig_push"]
    sb = stats.state
    states = np.concatenate([synthetic.episode(FRAMES, image_size=IMG, num_points=PTS, seed=s)["observation"]["state"]
                             for s in range(4)])
    np.testing.assert_allclose(sb.min, states.min(0), atol=1e-6)  # every frame, not only the anchors
    varies = sb.max - sb.min > 1e-6
    wide = varies & ((1 + 2 * STATE_MARGIN) * (sb.max - sb.min) >= MIN_RANGE)  # narrower ones get MIN_RANGE
    np.testing.assert_allclose(sb.low[wide], (sb.min - STATE_MARGIN * (sb.max - sb.min))[wide], atol=1e-6)
    n = normalize(states, sb)
    np.testing.assert_allclose(n[:, ~varies & sb.mask], 0.0, atol=1e-6)  # constant dims map to 0
    assert np.abs(n[:, sb.mask]).max() < 0.84  # the extremes (first frames included) sit at +-0.83
    # The training samples' states and the evaluator's use the same rule.
    for b in _batches(_config(rig_dir, tmp_path), stage="sft"):
        got = b.observation.state[:, sb.mask]
        assert np.abs(got).max() < 0.84
        # each sample's state is one of the frames normalized by the same bounds
        assert all(np.abs(n[:, sb.mask] - row).max(1).min() < 1e-5 for row in got)
    cfg = mla_config("tiny")
    rig = RigObservation(
        image=jnp.zeros((len(states), 64, 64, 3), jnp.uint8), wrist_image=jnp.zeros((len(states), 64, 64, 3), jnp.uint8),
        depth=jnp.zeros((len(states), 64, 64)), point_cloud=jnp.zeros((len(states), cfg.num_points, 3)),
        num_valid_points=jnp.zeros((len(states),), jnp.int32), tactile=jnp.zeros((len(states), 1, 12)),
        state=jnp.asarray(states), joint_pos=jnp.zeros((len(states), 9)), joint_vel=jnp.zeros((len(states), 9)),
        object_pose=jnp.zeros((len(states), 0)),
        fingertip_pos=jnp.zeros((len(states), 1, 3)), intrinsics=jnp.broadcast_to(jnp.eye(3), (len(states), 3, 3)),
        extrinsics=jnp.broadcast_to(jnp.eye(4), (len(states), 4, 4)))
    tokens = jnp.zeros((len(states), cfg.max_text_len), jnp.int32)
    obs = rig_to_model_observation(rig, tokens, jnp.ones_like(tokens, bool), cfg, sb)
    np.testing.assert_allclose(np.asarray(obs.state), n, atol=1e-6)


def test_same_seed_same_batches(rig_dir, tmp_path):
    cfg = _config(rig_dir, tmp_path, shuffle_buffer=16, episode_shuffle_buffer=4)
    kw = dict(shuffle=True, repeat=True, limit=4, stage="sft")
    a = _batches(cfg, seed=3, **kw)
    b = _batches(cfg, seed=3, **kw)
    c = _batches(cfg, seed=4, **kw)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.observation.image, y.observation.image)
        np.testing.assert_array_equal(x.actions, y.actions)
        np.testing.assert_array_equal(x.observation.point_cloud, y.observation.point_cloud)
    assert any(not np.array_equal(x.observation.image, z.observation.image) for x, z in zip(a, c))


def test_processes_read_disjoint_shards(rig_dir, tmp_path):
    cfg = _config(rig_dir, tmp_path)
    shards = []
    for index in range(2):
        frames = set()
        for b in _batches(cfg, stage="pretrain", batch_size=1, process_index=index, process_count=2):
            frames |= {_frame_and_seed(c) for c in _colors(b.observation.image)}
        shards.append(frames)
    assert shards[0] and shards[1] and not shards[0] & shards[1]
    assert shards[0] | shards[1] == {(t, s) for t in ANCHORS for s in range(4)}
    assert {s for _, s in shards[0]}.isdisjoint({s for _, s in shards[1]})  # split by whole episodes


def _write_raw(root, name, episodes, *, drop=(), state_dim=7, nan_at=None):
    """A rig-like dataset bypassing the rig writer's validation (for malformed episodes).

    drop: observation keys left out of the schema; state_dim: the stored state length (TFDS
    fixes it for the whole dataset); nan_at: (episode, step) whose state gets a NaN.
    """
    layout = observation_layout((IMG, IMG), 1, PTS)
    feats = rlds_features((IMG, IMG), 1, PTS)
    step = feats["steps"].feature
    obs = {k: v for k, v in step["observation"].items() if k not in drop}
    if state_dim != 7:
        obs["state"] = tfds.features.Tensor(shape=(state_dim,), dtype=np.float32)
    new_step = tfds.features.FeaturesDict({**{k: v for k, v in step.items() if k != "observation"},
                                           "observation": tfds.features.FeaturesDict(obs)})
    features = tfds.features.FeaturesDict({"steps": tfds.features.Dataset(new_step),
                                           "episode_metadata": feats["episode_metadata"]})
    examples = []
    for i, ep in enumerate(episodes):
        state = np.array(ep["observation"]["state"])[:, :state_dim]
        t = len(state)
        valid_obs = dict(ep["observation"], state=np.zeros((t, 7), np.float32))
        ex = episode_to_example({**ep, "observation": valid_obs}, layout, 1, index=i)
        for k in drop:
            ex["steps"]["observation"].pop(k)
        if nan_at is not None and nan_at[0] == i:
            state[nan_at[1], 0] = np.nan
        ex["steps"]["observation"]["state"] = state
        examples.append((f"ep{i}", ex))
    tfds.dataset_builders.store_as_tfds_dataset(name=name, version="1.0.0", features=features,
                                                split_datasets={"train": examples}, data_dir=str(root),
                                                disable_shuffling=True)
    return root / name / "1.0.0"


def _small_episodes(n):
    return [synthetic.episode(8, image_size=IMG, num_points=PTS, stop=(2, 4), grip_frame=6, seed=s) for s in range(n)]


def test_missing_key_names_dataset_episode_step_key(tmp_path):
    path = _write_raw(tmp_path, "mla_rig_notac", _small_episodes(1), drop=("tactile",))
    with pytest.raises(DataError) as err:
        _batches(_config(path, tmp_path, name="mla_rig_notac"), stage="sft")
    msg = str(err.value)
    assert "mla_rig_notac" in msg and "episode" in msg and "step 0" in msg and "observation/tactile" in msg
    assert err.value.key == "observation/tactile"


def test_wrong_shape_names_episode_and_key(tmp_path):
    path = _write_raw(tmp_path, "mla_rig_badshape", _small_episodes(2), state_dim=6)  # 6 values, not 7
    with pytest.raises(DataError) as err:
        _batches(_config(path, tmp_path, name="mla_rig_badshape"), stage="sft")
    e = err.value
    assert e.dataset == "mla_rig_badshape" and e.step == 0 and e.key == "observation/state"
    assert "__" in e.episode and "(6,)" in str(e) and "(7)" in str(e)


def test_non_finite_value_names_the_step(tmp_path):
    path = _write_raw(tmp_path, "mla_rig_nan", _small_episodes(2), nan_at=(1, 3))
    with pytest.raises(DataError) as err:
        _batches(_config(path, tmp_path, name="mla_rig_nan"), stage="sft")
    e = err.value
    assert (e.dataset, e.step, e.key) == ("mla_rig_nan", 3, "observation/state") and e.episode.endswith("__1")
    assert "[dataset 'mla_rig_nan', episode " in str(e) and "step 3, key 'observation/state'] non-finite" in str(e)


def test_too_many_arms_and_unknown_dataset(rig_dir, tmp_path):
    two = synthetic.write_rig_dataset(tmp_path / "two", "bimanual", num_episodes=1, num_arms=2, image_size=IMG,
                                      num_points=PTS, num_frames=FRAMES)
    cfg = _config(two, tmp_path, name="mla_rig_bimanual")
    with pytest.raises(DataError, match="2 arms but the model has 1"):
        _batches(cfg, stage="sft")
    (b,) = _batches(cfg, stage="sft", num_arms=2, batch_size=3)
    assert b.actions.shape == (3, 2, 14) and b.observation.tactile.shape == (3, 2, 12)
    with pytest.raises(KeyError, match="not_a_dataset"):
        dataset_statistics(_config(rig_dir, tmp_path, name="not_a_dataset"))


def test_single_arm_data_pads_for_a_two_arm_model(rig_dir, tmp_path):
    (b,) = _batches(_config(rig_dir, tmp_path), stage="sft", num_arms=2, limit=1)
    assert b.actions.shape == (4, 2, 14) and np.all(b.actions[..., 7:] == 0)
    assert b.observation.state.shape == (4, 14) and np.all(b.observation.state[:, 7:] == 0)


def test_mixture_samples_by_weight(rig_dir, tmp_path):
    other = synthetic.write_rig_dataset(tmp_path / "lift", "lift", num_episodes=2, image_size=IMG, num_points=PTS,
                                        num_frames=FRAMES)
    cfg = DataConfig(datasets=(DatasetConfig("mla_rig_push", str(rig_dir), weight=3.0),
                               DatasetConfig("mla_rig_lift", str(other), weight=1.0)),
                     stats_cache_dir=str(tmp_path / "stats"), shuffle_buffer=0)
    counts = {"push": 0, "lift": 0}
    for b in _batches(cfg, stage="pretrain", batch_size=50, shuffle=True, repeat=True, limit=8):
        for row, m in zip(b.observation.text_tokens, b.observation.text_mask):
            counts["push" if "push" in TOKENIZER.decode(row[m]) else "lift"] += 1
    frac = counts["push"] / 400
    assert 0.68 < frac < 0.82, counts  # 0.75 expected; binomial sd ~0.022


@pytest.mark.skipif(not BRIDGE.exists(), reason="Bridge V2 sample not present")
def test_bridge_sample_to_batch(tmp_path):
    cfg = DataConfig(datasets=(DatasetConfig("bridge_dataset", str(BRIDGE)),), stats_cache_dir=str(tmp_path))
    stats = dataset_statistics(cfg)["bridge_dataset"]
    assert stats.num_episodes == 25 and stats.num_transitions == 250
    batches = _batches(cfg, stage="pretrain", batch_size=25, action_horizon=4, image_size=32)
    assert len(batches) == 10
    acts = np.concatenate([b.actions for b in batches])
    assert acts.shape == (250, 4, 7) and np.abs(acts).max() <= 1.0
    assert 0.0 <= acts[..., 6].min() and acts[..., 6].max() <= 1.0  # gripper passes through un-normalized
    assert acts[..., :6].min() == -1.0 and acts[..., :6].max() == 1.0  # clipped beyond q01/q99
    masks = np.concatenate([b.action_mask for b in batches])
    assert masks.sum() == 250 * 4 - 25 * (1 + 2 + 3)  # the last 3 frames of each episode run out
    o = batches[0].observation
    assert o.image.shape == (25, 32, 32, 3) and 0.0 <= o.image.min() and o.image.max() <= 1.0
    assert o.state_present.all() and not o.point_cloud_present.any()
    texts = {TOKENIZER.decode(r[m]) for b in batches for r, m in zip(b.observation.text_tokens, b.observation.text_mask)}
    assert any("put carrot on plate" in t for t in texts)
    (sft,) = _batches(cfg, stage="sft", limit=1)  # no depth: no point cloud, no tactile, even at SFT
    assert not sft.observation.point_cloud_present.any() and not sft.observation.tactile_present.any()


@pytest.mark.skipif(not BRIDGE.exists(), reason="Bridge V2 sample not present")
def test_pretrain_mixture_config_finds_available_datasets():
    cfg = mixture_config(str(SHARED / "data"))
    assert [d.name for d in cfg.datasets] == ["bridge_dataset"] and cfg.datasets[0].weight == pytest.approx(20.93)


def test_cached_samples_equal_the_uncached_ones_and_repeat(rig_dir, tmp_path):
    plain = _batches(_config(rig_dir, tmp_path), "sft")
    cached = _batches(_config(rig_dir, tmp_path, cache_samples=True), "sft", repeat=True, limit=2 * len(plain))
    for a, b in zip(plain + plain, cached):  # the second epoch replays the cached first one
        np.testing.assert_array_equal(np.asarray(a.observation.image), np.asarray(b.observation.image))
        np.testing.assert_array_equal(np.asarray(a.observation.point_cloud), np.asarray(b.observation.point_cloud))
        np.testing.assert_array_equal(np.asarray(a.actions), np.asarray(b.actions))


def test_wrist_camera_batches_only_for_a_model_that_reads_it(rig_dir, tmp_path):
    episodes = []
    for i in range(2):
        ep = synthetic.episode(num_frames=FRAMES, image_size=IMG, num_points=PTS, seed=i)
        ep["observation"]["wrist_image"] = 255 - ep["observation"]["image"]  # another colour per frame
        episodes.append(ep)
    wrist_dir = synthetic.write_rig_dataset(tmp_path / "wrist", "push", episodes=episodes, image_size=IMG,
                                            num_points=PTS)
    cfg = _config(wrist_dir, tmp_path)
    (read,) = _batches(cfg, stage="sft", limit=1, wrist_image=True)
    obs = read.observation
    assert obs.wrist_image.shape == (4, 24, 24, 3) and obs.wrist_image.dtype == np.float32
    assert obs.wrist_image_present.all()
    np.testing.assert_allclose(obs.wrist_image, 1.0 - obs.image, atol=1e-5)  # the same frame's wrist view
    (plain,) = _batches(cfg, stage="sft", limit=1)  # a model without it: the absent placeholder
    assert plain.observation.wrist_image.shape == (4, 1, 1, 3) and not plain.observation.wrist_image_present.any()
    assert not plain.observation.wrist_image.any()
    with pytest.raises(DataError, match=r"observation/wrist_image.*recorded without one.*--wrist-camera"):
        _batches(_config(rig_dir, tmp_path), stage="sft", limit=1, wrist_image=True)
