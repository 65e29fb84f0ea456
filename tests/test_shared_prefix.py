"""The shared-prefix training pass (MLAPolicy.forward_shared) against the tiled full-sequence form.

``compute_losses`` runs the prefix once and the r noisy suffixes on its KV cache by default
(``config.loss.shared_prefix``); ``shared_prefix=False`` tiles the observation r times. Both must
give the same total loss, loss parts and gradients for the same rng (tiny preset, float32), also
with absent modalities and right-padded text, where the suffix's RoPE positions start at the
number of *real* prefix tokens.

Tolerances: losses to a relative 1e-5; every element of each gradient leaf to an absolute
``1e-5 * max|leaf|``, i.e. relative to the leaf's largest entry (so a leaf with small entries is
not waved through by a fixed absolute 1e-5, nor one with large entries held to one it cannot
meet). The decoders' attention key biases have a gradient that is zero in exact arithmetic
(softmax ignores a shift shared by all keys); there both forms must only be rounding noise,
below ``1e-5 *`` the largest gradient entry of the model.
"""
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mla_jax.model.config import mla_config
from mla_jax.model.llama import Llama, init_cache, init_params
from mla_jax.model.presets import preset
from mla_jax.model.policy import MLAPolicy, init_policy, random_observation
from mla_jax.training import objective
from mla_jax.training import state as train_state
from mla_jax.training.config import default_config, model_config, validate
from mla_jax.training.data import synthetic_batch

B, R = 3, 3


def _config(stage, **model):
    c = default_config(stage)
    c.model.preset = "tiny"
    c.batch_size = B
    c.loss.diffusion_repeats = R
    c.loss.pc_group_size = 8
    c.decoders.width = 32
    c.decoders.num_layers = 1
    for k, v in model.items():
        c.model[k] = v
    return c


def _padded_batch(model, future):
    """Synthetic batch with absent modalities in different samples and right-padded text."""
    batch = synthetic_batch(model, B, 0, 0, future=future)
    obs = batch.observation
    text_lens = np.array([model.max_text_len, 5, 11])
    obs = obs.replace(
        text_mask=np.arange(model.max_text_len)[None] < text_lens[:, None],
        image_present=np.array([True, False, True]),
        point_cloud_present=np.array([True, True, False]),
        tactile_present=np.array([False, True, True]),
        state_present=np.array([True, False, True]),
    )
    action_mask = np.ones_like(batch.action_mask)
    if action_mask.shape[1] > 1:
        action_mask[2, -1] = False
    return jax.tree.map(jnp.asarray, batch.replace(observation=obs, action_mask=action_mask))


def _live_head(policy_params):
    """The final layer starts at zero (eps = 0, so no diffusion gradient reaches the backbone);
    give it weights so that the suffix pass carries signal into every gradient."""
    head = dict(policy_params["final_layer"])
    fc2 = dict(head["fc2"])
    fc2["kernel"] = 0.2 * jax.random.normal(jax.random.key(11), fc2["kernel"].shape)
    fc2["bias"] = 0.1 * jax.random.normal(jax.random.key(12), fc2["bias"].shape)
    return {**policy_params, "final_layer": {**head, "fc2": fc2}}


def _losses_and_grads(config, model, batch, shared):
    config = config.copy_and_resolve_references()
    config.loss.shared_prefix = shared
    validate(config)
    modules = objective.build_modules(config, model)
    params = train_state.init_params(modules, jax.random.key(1), batch)
    params["policy"] = _live_head(params["policy"])
    fn = jax.jit(jax.value_and_grad(lambda p, b, k: objective.compute_losses(modules, p, b, k), has_aux=True))
    (_, metrics), grads = fn(params, batch, jax.random.key(7))
    return metrics, grads


def _compare(config, model, batch):
    m_shared, g_shared = _losses_and_grads(config, model, batch, True)
    m_tiled, g_tiled = _losses_and_grads(config, model, batch, False)
    assert set(m_shared) == set(m_tiled)
    loss_rel = 0.0
    for k in m_tiled:
        a, b = float(m_shared[k]), float(m_tiled[k])
        assert np.isfinite(b)
        np.testing.assert_allclose(a, b, rtol=1e-5, err_msg=k)
        loss_rel = max(loss_rel, abs(a - b) / max(abs(b), 1e-30))
    flat_s = jax.tree_util.tree_flatten_with_path(g_shared)[0]
    flat_t = jax.tree_util.tree_flatten_with_path(g_tiled)[0]
    assert [p for p, _ in flat_s] == [p for p, _ in flat_t]
    global_max = max(float(np.abs(np.asarray(g)).max()) for _, g in flat_t)
    grad_rel = grad_abs = 0.0
    compared = 0
    for (path, gs), (_, gt) in zip(flat_s, flat_t):
        name = jax.tree_util.keystr(path)
        gs, gt = np.asarray(gs), np.asarray(gt)
        err = float(np.abs(gs - gt).max())
        grad_abs = max(grad_abs, err)
        if name.endswith("['key']['bias']"):
            # softmax ignores a bias added to every key: zero in exact arithmetic, rounding noise here
            assert max(np.abs(gs).max(), np.abs(gt).max()) <= 1e-5 * global_max, name
            continue
        scale = float(np.abs(gt).max())
        # (a leaf can be exactly zero in both, e.g. self-attention over the single tactile query)
        assert err <= 1e-5 * scale, f"{name}: max |diff| {err:.3g} vs leaf max {scale:.3g}"
        if scale > 0:
            grad_rel = max(grad_rel, err / scale)
            compared += 1
    assert compared > 0.9 * len(flat_t)  # the comparison is not vacuous
    print(f"\nmax loss rel diff {loss_rel:.2e}; max grad |diff| / leaf max {grad_rel:.2e} over {compared} leaves; "
          f"max grad |diff| {grad_abs:.2e} (largest gradient entry {global_max:.3g}); loss parts {sorted(m_tiled)}")
    return m_tiled


@pytest.mark.parametrize("stage, overrides", [
    ("sft", {}),
    ("post", {"action_horizon": 2}),
])
def test_shared_prefix_equals_tiled_losses_and_grads(stage, overrides):
    config = _config(stage, **overrides)
    model = model_config(config)
    metrics = _compare(config, model, _padded_batch(model, future=stage == "post"))
    if stage == "sft":
        assert {"contrastive", "contrastive/img_pc"} <= set(metrics)
    else:
        assert {"future/image", "future/point_cloud", "future/tactile"} <= set(metrics)


def test_shared_prefix_equals_tiled_with_scanned_layers():
    """The scanned backbone layout (two nn.scans) takes the same cache and context paths."""
    config = _config("sft")
    model = model_config(config)
    model = model.replace(llama=model.llama.replace(scan_layers=True))
    _compare(config, model, _padded_batch(model, future=False))


def test_forward_shared_outputs_match_tiled_call():
    """Policy level: eps of every copy, copy 0's features / last_hidden, and the parameter tree."""
    cfg = mla_config("tiny", action_horizon=2)
    model = MLAPolicy(cfg)
    params = init_policy(cfg, jax.random.key(0))
    params = {"params": _live_head(params["params"])}
    obs = random_observation(cfg, B, seed=1)
    obs = obs.replace(text_mask=jnp.arange(cfg.max_text_len)[None] < jnp.array([3, 24, 9])[:, None],
                      image_present=jnp.array([True, False, True]),
                      point_cloud_present=jnp.array([False, True, True]))
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(B, R, cfg.action_horizon, cfg.action_dim)), jnp.float32)
    t = jnp.asarray(rng.integers(0, cfg.num_train_timesteps, (B, R)), jnp.int32)
    shared = jax.jit(lambda p, o, x, t: model.apply(p, o, x, t, method=MLAPolicy.forward_shared))(params, obs, x, t)
    tiled_obs = jax.tree.map(lambda a: jnp.concatenate([a] * R), obs)
    copy_major = lambda a: jnp.swapaxes(a, 0, 1).reshape((R * B,) + a.shape[2:])
    full = jax.jit(lambda p, o, x, t: model.apply(p, o, x, t))(params, tiled_obs, copy_major(x), copy_major(t))
    assert shared.prediction.shape == (B, R, cfg.action_horizon, cfg.action_dim)
    np.testing.assert_allclose(copy_major(shared.prediction), full.prediction, atol=1e-5)
    assert np.abs(np.asarray(shared.prediction[:, 0] - shared.prediction[:, 1])).max() > 1e-4  # copies differ
    for name in ("image_features", "point_features", "tactile_features", "point_centers", "last_hidden"):
        np.testing.assert_allclose(getattr(shared, name), getattr(full, name)[:B], atol=1e-5, err_msg=name)
    np.testing.assert_array_equal(shared.token_mask, full.token_mask[:B])
    # forward_shared creates no parameter of its own: init through it gives the same tree
    via_shared = jax.eval_shape(lambda k: nn.meta.unbox(model.init(k, obs, x, t, method=MLAPolicy.forward_shared)),
                                jax.random.key(0))
    shapes = lambda tree: jax.tree.map(lambda a: (a.shape, a.dtype), tree)
    assert shapes(via_shared) == shapes(params)
    with pytest.raises(ValueError, match="timesteps: expected shape"):
        model.apply(params, obs, x, t[:, :1], method=MLAPolicy.forward_shared)


@pytest.mark.parametrize("scan_layers", [False, True])
def test_llama_context_with_segments_equals_separate_full_forwards(scan_layers):
    """Two packed 3-token segments on a read-only prefix context = each one after the prefix."""
    cfg = preset("tiny", scan_layers=scan_layers)
    variables = nn.meta.unbox(jax.jit(lambda k: init_params(cfg, k))(jax.random.key(0)))
    p, s, b = 6, 3, 2
    rng = np.random.default_rng(0)
    prefix = jnp.asarray(rng.normal(size=(b, p, cfg.d_model)), jnp.float32)
    segs = jnp.asarray(rng.normal(size=(b, 2, s, cfg.d_model)), jnp.float32)
    mask = jnp.ones((b, p), bool).at[1, 2].set(False)  # a padded prefix slot
    model = Llama(cfg)
    start = mask.sum(1)

    @jax.jit
    def packed(v):
        pos = jnp.cumsum(mask, 1) - mask
        ctx = model.apply(v, prefix, pos, mask, cache=init_cache(cfg, b, p), cache_index=0).cache
        q = start[:, None] + jnp.tile(jnp.arange(s), 2)[None]
        seg = jnp.broadcast_to(jnp.repeat(jnp.arange(2), s)[None], (b, 2 * s))
        out = model.apply(v, segs.reshape(b, 2 * s, -1), q, jnp.ones((b, 2 * s), bool), context=ctx, segment_ids=seg)
        assert out.cache is None
        return out.last_hidden.reshape(b, 2, s, -1)

    @jax.jit
    def separate(v, k):
        full_mask = jnp.concatenate([mask, jnp.ones((b, s), bool)], 1)
        pos = jnp.cumsum(full_mask, 1) - full_mask
        return model.apply(v, jnp.concatenate([prefix, segs[:, k]], 1), pos, full_mask).last_hidden[:, p:]

    got = packed(variables)
    for k in range(2):
        np.testing.assert_allclose(got[:, k], separate(variables, k), atol=1e-5)
    ctx = init_cache(cfg, b, p)
    with pytest.raises(ValueError, match="either cache"):
        model.apply(variables, prefix, jnp.zeros((b, p), jnp.int32), mask, cache=ctx, context=ctx)
    with pytest.raises(ValueError, match="segment_ids must be integer"):
        model.apply(variables, prefix, jnp.zeros((b, p), jnp.int32), mask, context=ctx,
                    segment_ids=jnp.zeros((b, p + 1), jnp.int32))


def test_shared_prefix_config_switch_is_validated():
    c = default_config("sft")
    assert c.loss.shared_prefix is True
    with pytest.raises(TypeError):  # the ConfigDict keeps the field a bool
        c.loss.shared_prefix = 1
    c.loss.shared_prefix = None  # but lets None through; validate names the key
    with pytest.raises(ValueError, match="config.loss.shared_prefix must be True or False"):
        validate(c)


def test_sample_prediction_learns_the_clean_chunk():
    """prediction_type='sample': an untrained policy (zero last layer, prediction 0) has the diffusion
    loss mean(a^2) over the valid action elements (hand formula), and the two passes still agree."""
    config = _config("sft", prediction_type="sample", clip_sample=True, action_horizon=2)
    config.loss.contrastive_weight = 0.0
    model = model_config(config)
    assert model.prediction_type == "sample" and model.clip_sample
    batch = _padded_batch(model, future=False)
    modules = objective.build_modules(config, model)
    params = train_state.init_params(modules, jax.random.key(1), batch)
    _, metrics = jax.jit(lambda p, b, k: objective.compute_losses(modules, p, b, k))(params, batch, jax.random.key(7))
    a, m = np.asarray(batch.actions), np.asarray(batch.action_mask)
    want = float((a ** 2 * m[..., None]).sum() / (m.sum() * a.shape[-1]))
    np.testing.assert_allclose(float(metrics["diffusion"]), want, rtol=1e-5)
    _compare(config, model, batch)
