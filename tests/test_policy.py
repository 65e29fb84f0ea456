"""MLAPolicy (tiny preset): sequence rules, KV-cached sampling, masking, input validation; MLAConfig."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mla_jax.model.config import DEFAULT_MODALITIES, MLAConfig, mla_config
from mla_jax.model.policy import (
    MLAPolicy, init_policy, random_observation, sample_actions, sample_actions_uncached, timestep_embedding,
    token_layout, validate_observation)

B = 2


# ----------------------------------------------------------------------------------- config

def test_presets_token_counts_and_layout():
    want = {"tiny": (4, 8, 24), "small": (64, 64, 80), "7b": (256, 256, 64)}
    for name, (ti, tp, text) in want.items():
        cfg = mla_config(name)
        assert (cfg.num_image_tokens, cfg.num_point_tokens, cfg.max_text_len) == (ti, tp, text)
        layout = token_layout(cfg)
        stops = [0] + [stop for _, stop in layout.values()]
        assert [start for start, _ in layout.values()] == stops[:-1]  # contiguous, in sequence order
        assert layout["actions"] == (cfg.seq_len - cfg.action_horizon, cfg.seq_len)
        assert layout["timestep"][0] == cfg.prefix_len
    cfg = mla_config("7b")
    assert cfg.seq_len == 1 + 256 + 256 + 1 + 64 + 1 + 1 + 1
    assert cfg.llama.d_model == 4096 and cfg.action_dim == 7


def test_config_dict_round_trip_and_derived_fields():
    cfg = mla_config("tiny", num_arms=2, action_horizon=3, modalities=("image", "state"))
    assert cfg.action_dim == 14 and cfg.state_dim == 14
    assert cfg.num_point_tokens == 0 and cfg.num_tactile_tokens == 0
    d = cfg.to_dict()
    assert isinstance(d["llama"], dict) and d["point_stages"] == [[32, 8], [16, 8], [8, 8]]
    assert d["point_widths"] == [32, 64, 64]
    assert MLAConfig.from_dict(d) == cfg
    with pytest.raises(ValueError, match="unknown keys"):
        MLAConfig.from_dict({**d, "colour": 1})


@pytest.mark.parametrize("overrides, match", [
    (dict(modalities=("image", "sonar")), r"modalities.*'sonar'"),
    (dict(image_size=30), "image_size=30 is not a multiple of patch_size=14"),
    (dict(point_stages=((80, 8),)), r"point_stages\[0\]"),
    (dict(num_ddim_steps=0), "num_ddim_steps"),
    (dict(prediction_type="x0"), r"prediction_type='x0'"),
    (dict(max_text_len=5000), "max_seq_len"),
])
def test_config_rejects_bad_values(overrides, match):
    with pytest.raises(ValueError, match=match):
        mla_config("tiny", **overrides)


def test_timestep_embedding_hand_formula():
    t = jnp.array([0, 7])
    emb = np.asarray(timestep_embedding(t, 8))
    freqs = np.exp(-np.log(10000.0) * np.arange(4) / 4)
    np.testing.assert_allclose(emb[1], np.concatenate([np.cos(7 * freqs), np.sin(7 * freqs)]), rtol=1e-5)
    np.testing.assert_allclose(emb[0], [1, 1, 1, 1, 0, 0, 0, 0])


# ----------------------------------------------------------------------------------- model

@pytest.fixture(scope="module")
def setup():
    cfg = mla_config("tiny")
    model = MLAPolicy(cfg)
    params = init_policy(cfg, jax.random.key(0), B)
    zero_eps_params = params
    # The last layer starts at zero (eps = 0 everywhere); give it weights so outputs carry signal.
    fc2 = dict(params["params"]["final_layer"]["fc2"])
    fc2["kernel"] = 0.2 * jax.random.normal(jax.random.key(1), fc2["kernel"].shape)
    fc2["bias"] = 0.1 * jax.random.normal(jax.random.key(2), fc2["bias"].shape)
    params = jax.tree.map(lambda x: x, params)
    params["params"]["final_layer"] = {**params["params"]["final_layer"], "fc2": fc2}
    forward = jax.jit(lambda p, o, x, t: model.apply(p, o, x, t))
    return dict(cfg=cfg, model=model, params=params, zero_eps_params=zero_eps_params, forward=forward)


def _observation(cfg, seed=0, text_lens=(10, 5)):
    obs = random_observation(cfg, B, seed)
    return obs.replace(text_mask=jnp.arange(cfg.max_text_len)[None] < jnp.asarray(text_lens)[:, None])


def _actions(cfg, seed):
    rng = np.random.default_rng(seed)
    return (jnp.asarray(rng.normal(size=(B, cfg.action_horizon, cfg.action_dim)), jnp.float32),
            jnp.asarray(rng.integers(0, cfg.num_train_timesteps, (B,)), jnp.int32))


def test_output_shapes_and_zero_init_head(setup):
    cfg, fwd = setup["cfg"], setup["forward"]
    obs = _observation(cfg)
    x, t = _actions(cfg, 0)
    out = fwd(setup["params"], obs, x, t)
    d = cfg.d_model
    assert out.prediction.shape == (B, 1, 7) and out.prediction.dtype == jnp.float32
    assert out.image_features.shape == (B, 4, d) and out.point_features.shape == (B, 8, d)
    assert out.tactile_features.shape == (B, 1, d) and out.point_centers.shape == (B, 8, 3)
    assert out.last_hidden.shape == (B, cfg.seq_len, d) and out.token_mask.shape == (B, cfg.seq_len)
    text0, _ = token_layout(cfg)["text"]
    np.testing.assert_array_equal(np.asarray(out.token_mask[:, text0:text0 + cfg.max_text_len]),
                                  np.asarray(obs.text_mask))
    assert np.abs(np.asarray(out.prediction)).max() > 1e-3
    # An untrained head predicts exactly zero noise (zero-initialised last layer, as in the official code).
    np.testing.assert_array_equal(np.asarray(fwd(setup["zero_eps_params"], obs, x, t).prediction), 0.0)


def test_prefix_is_causally_independent_of_actions_and_timestep(setup):
    cfg, fwd = setup["cfg"], setup["forward"]
    obs = _observation(cfg)
    out_a = fwd(setup["params"], obs, *_actions(cfg, 0))
    out_b = fwd(setup["params"], obs, *_actions(cfg, 1))
    p = cfg.prefix_len
    np.testing.assert_array_equal(np.asarray(out_a.last_hidden[:, :p]), np.asarray(out_b.last_hidden[:, :p]))
    for name in ("image_features", "point_features", "tactile_features"):
        np.testing.assert_array_equal(np.asarray(getattr(out_a, name)), np.asarray(getattr(out_b, name)))
    assert np.abs(np.asarray(out_a.prediction - out_b.prediction)).max() > 1e-4  # the suffix does see its inputs


def test_cached_denoise_equals_full_forward(setup):
    cfg, model, params = setup["cfg"], setup["model"], setup["params"]
    obs = _observation(cfg)
    x, t = _actions(cfg, 3)
    cache, prefix_len = jax.jit(lambda p, o: model.apply(p, o, method=MLAPolicy.encode_prefix))(params, obs)
    assert prefix_len == cfg.prefix_len
    eps = jax.jit(lambda p, c, x, t: model.apply(p, c, x, t, method=MLAPolicy.denoise_suffix))(params, cache, x, t)
    full = setup["forward"](params, obs, x, t).prediction
    np.testing.assert_allclose(np.asarray(eps), np.asarray(full), atol=1e-5)


def test_kv_cached_sampling_equals_recomputation(setup):
    cfg, model, params = setup["cfg"], setup["model"], setup["params"]
    obs = _observation(cfg)
    rng = jax.random.key(7)
    cached = np.asarray(sample_actions(model, params, obs, rng, num_steps=4))
    full = np.asarray(sample_actions_uncached(model, params, obs, rng, num_steps=4))
    assert cached.shape == (B, cfg.action_horizon, cfg.action_dim)
    assert np.abs(cached - full).max() <= 1e-4
    # Different noise gives different actions; the same rng gives the same actions.
    other = np.asarray(sample_actions(model, params, obs, jax.random.key(8), num_steps=4))
    assert np.abs(other - cached).max() > 1e-3
    np.testing.assert_array_equal(np.asarray(sample_actions(model, params, obs, rng, num_steps=4)), cached)


def test_noise_scale_zero_makes_sampling_deterministic_and_one_is_the_default(setup):
    cfg, model, params = setup["cfg"], setup["model"], setup["params"]
    obs = _observation(cfg)
    a, b = jax.random.key(7), jax.random.key(8)
    np.testing.assert_array_equal(np.asarray(sample_actions(model, params, obs, a, noise_scale=1.0)),
                                  np.asarray(sample_actions(model, params, obs, a)))
    zero_a = np.asarray(sample_actions(model, params, obs, a, noise_scale=0.0))
    np.testing.assert_array_equal(zero_a, np.asarray(sample_actions(model, params, obs, b, noise_scale=0.0)))
    np.testing.assert_allclose(zero_a, np.asarray(sample_actions_uncached(model, params, obs, b, noise_scale=0.0)),
                               atol=1e-4)
    # in between, the draws still differ, by less than at full scale
    half = [np.asarray(sample_actions(model, params, obs, k, noise_scale=0.5)) for k in (a, b)]
    full = [np.asarray(sample_actions(model, params, obs, k)) for k in (a, b)]
    assert 1e-4 < np.abs(half[0] - half[1]).max() < np.abs(full[0] - full[1]).max()
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="noise_scale"):
            sample_actions(model, params, obs, a, noise_scale=bad)


@pytest.mark.parametrize("field, present", [
    ("image", "image_present"), ("point_cloud", "point_cloud_present"),
    ("tactile", "tactile_present"), ("state", "state_present")])
def test_absent_modality_values_do_not_matter(setup, field, present):
    cfg, fwd = setup["cfg"], setup["forward"]
    x, t = _actions(cfg, 0)
    obs = _observation(cfg).replace(**{present: jnp.array([False, True])})
    junk = np.asarray(getattr(obs, field)).copy()
    junk[0] = np.random.default_rng(5).normal(size=junk[0].shape) * 3.0
    obs_junk = obs.replace(**{field: jnp.asarray(junk)})
    out, out_junk = fwd(setup["params"], obs, x, t), fwd(setup["params"], obs_junk, x, t)
    for name in ("prediction", "last_hidden", "image_features", "point_features", "tactile_features", "point_centers"):
        np.testing.assert_array_equal(np.asarray(getattr(out, name)), np.asarray(getattr(out_junk, name)),
                                      err_msg=name)
    start, stop = token_layout(cfg)[field]
    assert not np.asarray(out.token_mask[0, start:stop]).any() and np.asarray(out.token_mask[1, start:stop]).all()
    # The same change in a present sample does move the output.
    present_junk = obs.replace(**{present: jnp.array([True, True]), field: jnp.asarray(junk)})
    moved = fwd(setup["params"], present_junk, x, t)
    base = fwd(setup["params"], obs.replace(**{present: jnp.array([True, True])}), x, t)
    assert np.abs(np.asarray(moved.prediction[0] - base.prediction[0])).max() > 1e-5


def test_padded_text_tokens_do_not_change_output(setup):
    cfg, fwd = setup["cfg"], setup["forward"]
    x, t = _actions(cfg, 0)
    obs = _observation(cfg, text_lens=(10, 5))
    tokens = np.asarray(obs.text_tokens).copy()
    tokens[0, 10:] = 7
    tokens[1, 5:] = cfg.llama.vocab_size + 100  # even ids outside the vocabulary are inert when padded
    out = fwd(setup["params"], obs, x, t)
    out_b = fwd(setup["params"], obs.replace(text_tokens=jnp.asarray(tokens)), x, t)
    np.testing.assert_array_equal(np.asarray(out.prediction), np.asarray(out_b.prediction))
    text0, _ = token_layout(cfg)["text"]
    np.testing.assert_array_equal(np.asarray(out.last_hidden[:, : text0 + 5]),
                                  np.asarray(out_b.last_hidden[:, : text0 + 5]))
    # A real (masked-in) token does matter.
    tokens[0, 3] = (tokens[0, 3] + 1) % cfg.llama.vocab_size
    out_c = fwd(setup["params"], obs.replace(text_tokens=jnp.asarray(tokens)), x, t)
    assert np.abs(np.asarray(out_c.prediction[0] - out.prediction[0])).max() > 1e-5


def test_positions_count_real_tokens_only(setup):
    """With positions over real tokens, a missing modality is equivalent to a config without it."""
    cfg, params = setup["cfg"], setup["params"]
    x, t = _actions(cfg, 0)
    obs = _observation(cfg).replace(tactile_present=jnp.zeros((B,), bool))
    with_slot = setup["forward"](params, obs, x, t).prediction
    cfg_none = dataclasses.replace(cfg, modalities=tuple(m for m in DEFAULT_MODALITIES if m != "tactile"))
    p = {"params": {k: v for k, v in params["params"].items() if k != "tactile_tokenizer"}}
    without = jax.jit(lambda p, o, x, t: MLAPolicy(cfg_none).apply(p, o, x, t).prediction)(p, obs, x, t)
    np.testing.assert_allclose(np.asarray(with_slot), np.asarray(without), atol=1e-5)


# ----------------------------------------------------------------------------------- validation

@pytest.mark.parametrize("change, match", [
    (lambda o: o.replace(image=o.image[:, :20]), r"observation.image: expected shape \(2, 28, 28, 3\), found \(2, 20, 28, 3\)"),
    (lambda o: o.replace(image=(o.image * 255).astype(jnp.uint8)), "observation.image: expected a floating dtype, found uint8"),
    (lambda o: o.replace(text_tokens=o.text_tokens.astype(jnp.float32)), "observation.text_tokens: expected a integer"),
    (lambda o: o.replace(text_mask=o.text_mask.astype(jnp.int32)), "observation.text_mask: expected a bool"),
    (lambda o: o.replace(state=o.state.at[1, 2].set(jnp.nan)), r"observation.state: NaN or inf in present sample\(s\) \[1\]"),
    (lambda o: o.replace(point_cloud=o.point_cloud.at[0, 0, 0].set(jnp.inf)), "observation.point_cloud: NaN or inf"),
    (lambda o: o.replace(text_tokens=o.text_tokens.at[0, 0].set(10**6)), "observation.text_tokens: ids must be in"),
    (lambda o: o.replace(tactile=o.tactile[:, :, :6]), r"observation.tactile: expected shape \(2, 1, 12\)"),
])
def test_bad_observation_raises_naming_the_field(setup, change, match):
    cfg = setup["cfg"]
    bad = change(_observation(cfg))
    with pytest.raises(ValueError, match=match):
        validate_observation(bad, cfg)
    with pytest.raises(ValueError, match=match):
        sample_actions(setup["model"], setup["params"], bad, jax.random.key(0))


def test_nan_in_absent_modality_is_accepted(setup):
    cfg = setup["cfg"]
    obs = _observation(cfg).replace(state=jnp.full((B, cfg.state_dim), jnp.nan, jnp.float32), state_present=jnp.zeros((B,), bool))
    validate_observation(obs, cfg)
    out = setup["forward"](setup["params"], obs, *_actions(cfg, 0))
    assert np.isfinite(np.asarray(out.prediction)).all()


def test_bad_suffix_and_sampling_args_raise(setup):
    cfg, model, params = setup["cfg"], setup["model"], setup["params"]
    obs = _observation(cfg)
    x, t = _actions(cfg, 0)
    with pytest.raises(ValueError, match=r"noisy_actions: expected shape \(2, 1, 7\), found \(2, 1, 6\)"):
        model.apply(params, obs, x[..., :6], t)
    with pytest.raises(ValueError, match="timesteps: expected an integer dtype"):
        model.apply(params, obs, x, t.astype(jnp.float32))
    with pytest.raises(ValueError, match="method"):
        sample_actions(model, params, obs, jax.random.key(0), method="euler")
    with pytest.raises(ValueError, match="num_steps"):
        sample_actions(model, params, obs, jax.random.key(0), num_steps=0)


# ----------------------------------------------------------------------------------- sizes, slow checks

def test_7b_head_parameter_counts_by_hand():
    cfg = mla_config("7b")
    shapes = jax.eval_shape(lambda key: init_policy(cfg, key), jax.random.key(0))["params"]
    count = lambda tree: int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(tree)))  # noqa: E731
    d, a = 4096, 7
    assert count(shapes["action_embedder"]) == (a * d + d) + (d * d + d)
    assert count(shapes["timestep_embedder"]) == (256 * d + d) + (d * d + d)
    assert count(shapes["final_layer"]) == d + (d * d + d) + (d * a + a)
    # LLaMA-2-7B's 6,738,415,616 with the embedding and output tables padded to 32064 rows.
    assert count(shapes["backbone"]) == 6_738_415_616 + 2 * 64 * d


def _random_head(params, seed=1):
    fc2 = params["params"]["final_layer"]["fc2"]
    fc2 = {"kernel": 0.2 * jax.random.normal(jax.random.key(seed), fc2["kernel"].shape), "bias": fc2["bias"]}
    return {"params": {**params["params"], "final_layer": {**params["params"]["final_layer"], "fc2": fc2}}}


@pytest.mark.slow
@pytest.mark.parametrize("method", ["ddim", "ddpm"])
def test_cached_sampling_equals_recomputation_small_preset(method):
    cfg = mla_config("small")
    model = MLAPolicy(cfg)
    params = _random_head(init_policy(cfg, jax.random.key(0)))
    obs = _observation(cfg)
    rng = jax.random.key(3)
    cached = np.asarray(sample_actions(model, params, obs, rng, num_steps=4, method=method))
    full = np.asarray(sample_actions_uncached(model, params, obs, rng, num_steps=4, method=method))
    assert np.abs(cached - full).max() <= 1e-4


@pytest.mark.slow
def test_bfloat16_policy_samples_finite_float32_actions():
    cfg = mla_config("tiny", llama_overrides={"dtype": "bfloat16"})
    model = MLAPolicy(cfg)
    params = _random_head(init_policy(cfg, jax.random.key(0), B))
    obs = _observation(cfg)
    cached = sample_actions(model, params, obs, jax.random.key(3))
    full = sample_actions_uncached(model, params, obs, jax.random.key(3))
    assert cached.dtype == jnp.float32 and np.isfinite(np.asarray(cached)).all()
    # bf16 activations: the two orders of computation agree to bf16 precision only.
    assert np.abs(np.asarray(cached) - np.asarray(full)).max() <= 5e-2 * (1 + np.abs(np.asarray(full)).max())


# ----------------------------------------------------------------------------------- wrist camera

def test_wrist_camera_is_a_second_image_input_behind_the_modalities_switch(setup):
    """'wrist_image' adds its own patch tokens after the main image's; the policy reads them when
    present and ignores any value when absent; a policy without it takes the 1x1 placeholder."""
    cfg = dataclasses.replace(setup["cfg"], modalities=DEFAULT_MODALITIES + ("wrist_image",))
    layout = token_layout(cfg)
    assert layout["wrist_image"] == (layout["image"][1], layout["image"][1] + 4)
    assert cfg.prefix_len == setup["cfg"].prefix_len + 4
    params = init_policy(cfg, jax.random.key(0), B)
    assert "wrist_image_tokenizer" in params["params"] and "image_tokenizer" in params["params"]
    fc2 = params["params"]["final_layer"]["fc2"]
    params["params"]["final_layer"]["fc2"] = {**fc2, "kernel": 0.2 * jax.random.normal(jax.random.key(1),
                                                                                        fc2["kernel"].shape)}
    fwd = jax.jit(lambda p, o, x, t: MLAPolicy(cfg).apply(p, o, x, t).prediction)
    x, t = _actions(cfg, 0)
    obs = _observation(cfg)
    other = obs.replace(wrist_image=1.0 - obs.wrist_image)
    base = np.asarray(fwd(params, obs, x, t))
    assert np.abs(np.asarray(fwd(params, other, x, t)) - base).max() > 1e-4  # it reads the wrist camera
    absent = jnp.zeros((B,), bool)
    np.testing.assert_array_equal(np.asarray(fwd(params, obs.replace(wrist_image_present=absent), x, t)),
                                  np.asarray(fwd(params, other.replace(wrist_image_present=absent), x, t)))
    with pytest.raises(ValueError, match=r"observation.wrist_image: expected shape \(2, 28, 28, 3\), found \(2, 1, 1, 3\)"):
        validate_observation(obs.replace(wrist_image=jnp.zeros((B, 1, 1, 3))), cfg)
    # the paper's inputs (no wrist camera): the placeholder is accepted and changes nothing
    plain = _observation(setup["cfg"])
    placeholder = plain.replace(wrist_image=jnp.zeros((B, 1, 1, 3)), wrist_image_present=absent)
    np.testing.assert_array_equal(np.asarray(setup["forward"](setup["params"], plain, x, t).prediction),
                                  np.asarray(setup["forward"](setup["params"], placeholder, x, t).prediction))


def test_the_modality_specs_drive_the_layout_the_checks_and_the_dummies():
    from mla_jax.model.config import MODALITIES
    from mla_jax.model.policy import dummy_observation
    from mla_jax.types import MODALITY_SPECS, empty_observation

    cfg = mla_config("tiny", modalities=MODALITIES, num_arms=2)
    layout, obs = token_layout(cfg), dummy_observation(cfg, 3)
    befores = [s.name for s in MODALITY_SPECS if not s.after_text]
    assert list(layout) == ["bos"] + befores + ["text", "state", "timestep", "actions"]
    # the hand-worked token counts of the tiny preset: 8 point tokens, 2 x (28/14)^2 patches, 2 arms, 1 state
    assert {s.name: layout[s.name][1] - layout[s.name][0] for s in MODALITY_SPECS} == {
        "point_cloud": 8, "image": 4, "wrist_image": 4, "tactile": 2, "state": 1}
    for spec in MODALITY_SPECS:
        assert getattr(obs, spec.name).shape == (3,) + spec.sample_shape(cfg)
        assert np.asarray(getattr(obs, spec.flag)).all()
    assert obs.state.shape == (3, 14) and obs.tactile.shape == (3, 2, 12)
    validate_observation(obs, cfg)
    empty = empty_observation(2, image_size=16, num_points=32, num_arms=1, state_dim=21, text_len=5)
    assert empty.state.shape == (2, 21) and empty.wrist_image.shape == (2, 16, 16, 3)
    assert not any(np.asarray(getattr(empty, s.flag)).any() for s in MODALITY_SPECS)
    assert not np.asarray(empty.text_mask).any()
