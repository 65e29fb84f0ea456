"""q01/q99 normalization: hand-worked values, round trip, gripper untouched, JSON files."""
import json

import numpy as np
import pytest

from mla_jax.data.normalization import (Bounds, DatasetStatistics, cache_key, gripper_mask, load_stats, normalize,
                                        read_cached, save_stats, unnormalize, write_cached)


def _bounds(q01, q99, mask=None):
    q01, q99 = np.asarray(q01, np.float32), np.asarray(q99, np.float32)
    z = np.zeros_like(q01)
    return Bounds(q01=q01, q99=q99, mean=z, std=z, min=z, max=z,
                  mask=gripper_mask(len(q01)) if mask is None else np.asarray(mask))


def test_hand_worked_values():
    b = _bounds([0, -1, 0, 0, 0, 0, 0], [2, 1, 4, 1, 1, 1, 1])
    x = np.array([1.0, 0.5, 5.0, 0.25, 0.0, 1.0, 0.3], np.float32)
    # 2(x - q01)/(q99 - q01) - 1 on dims 0..5, clipped; gripper (dim 6) passes through
    np.testing.assert_allclose(normalize(x, b), [0.0, 0.5, 1.0, -0.5, -1.0, 1.0, 0.3], atol=1e-6)


def test_round_trip_inside_bounds_and_gripper_untouched():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(1000, 14)).astype(np.float32)
    x[:, [6, 13]] = rng.random((1000, 2))
    b = Bounds.from_samples(x)
    np.testing.assert_array_equal(b.mask, [True] * 6 + [False] + [True] * 6 + [False])
    inside = np.clip(x, b.q01, b.q99)
    n = normalize(inside, b)
    assert n[:, b.mask].min() >= -1 and n[:, b.mask].max() <= 1
    np.testing.assert_array_equal(n[:, ~b.mask], inside[:, ~b.mask])
    np.testing.assert_allclose(unnormalize(n, b), inside, atol=1e-5)


def test_quantiles_match_numpy():
    x = np.random.default_rng(1).uniform(-3, 5, (501, 7))
    b = Bounds.from_samples(x)
    np.testing.assert_allclose(b.q01, np.percentile(x, 1, axis=0), rtol=1e-5)
    np.testing.assert_allclose(b.q99, np.percentile(x, 99, axis=0), rtol=1e-5)


def test_constant_dimension_is_finite():
    b = _bounds([1.0] * 7, [1.0] * 7)
    out = normalize(np.ones((2, 7), np.float32), b)
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(out[:, :6], -1.0)


def test_dimension_mismatch_raises():
    with pytest.raises(ValueError, match="last dim 6"):
        normalize(np.zeros((2, 6)), _bounds([0] * 7, [1] * 7))


def test_save_load_stats(tmp_path):
    x = np.random.default_rng(2).normal(size=(50, 7))
    stats = {"a": DatasetStatistics(action=Bounds.from_samples(x), state=None, num_transitions=50, num_episodes=5,
                                    cache_key="k")}
    path = tmp_path / "ckpt" / "dataset_statistics.json"
    save_stats(path, stats)
    back = load_stats(path)
    np.testing.assert_array_equal(back["a"].action.q99, stats["a"].action.q99)
    np.testing.assert_array_equal(back["a"].action.mask, stats["a"].action.mask)
    assert back["a"].state is None and back["a"].num_episodes == 5
    with pytest.raises(FileNotFoundError, match="missing.json"):
        load_stats(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"a": {"action": {"q01": [0]}}}))
    with pytest.raises(ValueError, match="bad.json"):
        load_stats(bad)


def test_cache_key_and_cache_files(tmp_path):
    k1 = cache_key("/d/x/1.0.0", "1.0.0", {"rotation": "delta"})
    assert k1 == cache_key("/d/x/1.0.0", "1.0.0", {"rotation": "delta"})
    assert k1 != cache_key("/d/x/1.0.0", "1.0.0", {"rotation": "absolute"})
    assert k1 != cache_key("/d/y/1.0.0", "1.0.0", {"rotation": "delta"})
    s = DatasetStatistics(action=Bounds.from_samples(np.eye(7)), state=Bounds.from_samples(np.eye(7)),
                          num_transitions=7, num_episodes=1, cache_key=k1)
    assert read_cached(tmp_path, "x", k1) is None
    write_cached(tmp_path, "x", s)
    back = read_cached(tmp_path, "x", k1)
    np.testing.assert_array_equal(back.state.q01, s.state.q01)


def test_minmax_rule_keeps_every_sample_inside_and_margin():
    """States: [min, max] widened by the margin, so the data's extremes (the home pose) are not clipped."""
    from mla_jax.data.normalization import STATE_MARGIN

    rng = np.random.default_rng(3)
    x = rng.normal(size=(400, 7)).astype(np.float32)
    x[0, :3] = x[:, :3].max(0) + 0.5  # an extreme first frame, as every rig episode's home pose
    b = Bounds.from_samples(x, rule="minmax")
    w = b.max - b.min
    np.testing.assert_allclose(b.low, b.min - STATE_MARGIN * w, rtol=1e-6)
    np.testing.assert_allclose(b.high, b.max + STATE_MARGIN * w, rtol=1e-6)
    n = normalize(x, b)
    edge = 1.0 / (1.0 + 2 * STATE_MARGIN)
    assert np.abs(n[:, b.mask]).max() <= edge + 1e-5 and np.abs(n[:, b.mask]).max() < 1.0
    np.testing.assert_allclose(n[0, :3], edge, atol=1e-5)  # the extreme sits at 0.83, not at the clip
    np.testing.assert_allclose(unnormalize(n, b), x, atol=1e-5)  # nothing was clipped
    # The quantile rule (actions) saturates that frame.
    assert np.all(normalize(x, Bounds.from_samples(x))[0, :3] == 1.0)
    with pytest.raises(ValueError, match="rule"):
        Bounds.from_samples(x, rule="nope")
    # A dimension constant in the data maps to 0 (unit half-width), not to an edge.
    c = np.ones((5, 7), np.float32)
    np.testing.assert_allclose(normalize(c, Bounds.from_samples(c, rule="minmax"))[:, :6], 0.0, atol=1e-6)


def test_bounds_json_with_and_without_low_high():
    x = np.random.default_rng(4).normal(size=(50, 7))
    b = Bounds.from_samples(x, rule="minmax")
    back = Bounds.from_json(json.loads(json.dumps(b.to_json())))
    np.testing.assert_array_equal(back.low, b.low)
    np.testing.assert_array_equal(normalize(x.astype(np.float32), back), normalize(x.astype(np.float32), b))
    # Statistics saved before low/high existed keep normalizing over [q01, q99], as they were trained.
    old = {k: v for k, v in b.to_json().items() if k not in ("low", "high")}
    legacy = Bounds.from_json(old)
    assert legacy.low is None and legacy.high is None
    np.testing.assert_array_equal(normalize(x.astype(np.float32), legacy),
                                  normalize(x.astype(np.float32), Bounds.from_samples(x)))
    # quantile bounds of ranges wider than MIN_RANGE are q01/q99 themselves
    q = Bounds.from_samples(x)
    np.testing.assert_array_equal(q.low, q.q01)
    np.testing.assert_array_equal(q.high, q.q99)


def test_narrow_ranges_are_widened_to_min_range_around_the_data():
    from mla_jax.data.normalization import MIN_RANGE

    rng = np.random.default_rng(5)
    # dim 0: a real 5 cm spread; dim 1: 1e-4 rad of noise around 0.2; dim 2: constant 0.001
    x = np.stack([rng.uniform(0.4, 0.45, 200), 0.2 + rng.normal(0, 1e-4, 200), np.full(200, 0.001)], 1)
    for rule in ("quantile", "minmax"):
        b = Bounds.from_samples(x, mask=np.ones(3, bool), rule=rule)
        widths = b.hi - b.lo
        assert widths[0] > 0.04 and widths[1] == pytest.approx(MIN_RANGE, rel=1e-4)
        n = normalize(x.astype(np.float32), b)
        # the noise dim stays near 0 instead of spanning [-1, 1]; the real spread still does
        assert np.abs(n[:, 1]).max() < 0.1 and np.abs(n[:, 2]).max() < 1e-3
        assert n[:, 0].max() - n[:, 0].min() > 1.5


def test_reads_openvla_statistics_as_a_third_party_writes_them(tmp_path):
    # OpenVLA's dataset_statistics.json: q01/q99 normalization, mask on the action, none on proprio
    openvla = {"bridge_orig": {
        "action": {"mean": [0.0] * 7, "std": [1.0] * 7, "max": [2.0] * 7, "min": [-2.0] * 7,
                   "q01": [-1.0, -0.5, -0.25, -1, -1, -1, 0], "q99": [1.0, 0.5, 0.75, 1, 1, 1, 1],
                   "mask": [True] * 6 + [False]},
        "proprio": {"mean": [0.0] * 7, "std": [1.0] * 7, "max": [1.0] * 7, "min": [-1.0] * 7,
                    "q01": [-0.5] * 7, "q99": [0.5] * 7},
        "num_transitions": 120, "num_trajectories": 3}}
    path = tmp_path / "dataset_statistics.json"
    path.write_text(json.dumps(openvla))
    stats = load_stats(path)["bridge_orig"]
    assert stats.num_transitions == 120 and stats.num_episodes == 3
    # q01 -> -1, q99 -> +1, the gripper passes through (worked by hand)
    a = normalize(np.array([[0.0, 0.5, 0.25, 0, 0, 0, 0.7]], np.float32), stats.action)
    np.testing.assert_allclose(a, [[0.0, 1.0, 0.0, 0, 0, 0, 0.7]], atol=1e-6)
    np.testing.assert_array_equal(stats.state.mask, gripper_mask(7))
    # what we write is OpenVLA's layout again (plus our low/high), and reads back the same
    save_stats(tmp_path / "again.json", {"bridge_orig": stats})
    again = json.loads((tmp_path / "again.json").read_text())["bridge_orig"]
    assert {"action", "proprio", "num_transitions", "num_trajectories"} <= set(again)
    assert {"mean", "std", "max", "min", "q01", "q99", "mask"} <= set(again["action"])


def test_openpi_norm_stats_round_trip_keeps_the_policy_range(tmp_path):
    x = np.random.default_rng(3).normal(size=(200, 7))
    stats = DatasetStatistics(action=Bounds.from_samples(x, rule="minmax", margin=0.0),
                              state=Bounds.from_samples(x), num_transitions=200, num_episodes=4)
    written = stats.to_openpi()
    assert set(written["norm_stats"]) == {"actions", "state"}
    assert set(written["norm_stats"]["actions"]) == {"mean", "std", "q01", "q99"}
    folder = tmp_path / "assets" / "mla_rig_push"
    folder.mkdir(parents=True)
    (folder / "norm_stats.json").write_text(json.dumps(written))
    back = load_stats(folder / "norm_stats.json")["mla_rig_push"]
    # openpi maps [-1, 1] over q01/q99: those carry our min/max range, so both unnormalize alike
    y = np.linspace(-1, 1, 14, dtype=np.float32).reshape(2, 7)
    np.testing.assert_allclose(unnormalize(y, back.action), unnormalize(y, stats.action), rtol=1e-6)
    (folder / "junk.json").write_text("{not json")
    with pytest.raises(ValueError, match="junk.json: not JSON"):
        load_stats(folder / "junk.json")


def test_a_workdir_exports_openvla_and_openpi_statistics(tmp_path):
    from mla_jax.training.checkpoints import Checkpointer

    stats = DatasetStatistics(action=Bounds.from_samples(np.eye(7), rule="minmax", margin=0.0),
                              state=Bounds.from_samples(np.eye(7) * 2), num_transitions=7, num_episodes=1)
    ckpt = Checkpointer(tmp_path / "run")
    ckpt.write_readable({"train_config": {}, "model_config": {}, "dataset_statistics": {"mla_rig_push": stats.to_json()}})
    ckpt.close()
    openvla = json.loads((tmp_path / "run" / "dataset_statistics.json").read_text())
    assert openvla["mla_rig_push"]["num_trajectories"] == 1 and len(openvla["mla_rig_push"]["proprio"]["q01"]) == 7
    openpi = load_stats(tmp_path / "run" / "assets" / "mla_rig_push" / "norm_stats.json")
    np.testing.assert_allclose(openpi["mla_rig_push"].action.lo, stats.action.lo)
    np.testing.assert_allclose(openpi["mla_rig_push"].state.hi, stats.state.hi)
