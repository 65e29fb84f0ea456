"""Diffusion schedule and samplers against diffusers (PyTorch) and hand-worked formulas."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mla_jax.model import diffusion as dif

torch = pytest.importorskip("torch")
diffusers = pytest.importorskip("diffusers")


def _ddim_ref(**kw):
    return diffusers.DDIMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=False, **kw)


def test_cosine_betas_equal_diffusers_and_hand_formula():
    sched = dif.make_schedule(100, "squaredcos_cap_v2")
    ref = _ddim_ref()
    np.testing.assert_allclose(np.asarray(sched.betas), ref.betas.numpy(), rtol=0, atol=1e-7)
    np.testing.assert_allclose(np.asarray(sched.alphas_cumprod), ref.alphas_cumprod.numpy(), rtol=1e-6, atol=1e-9)
    abar = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    assert float(sched.betas[0]) == pytest.approx(1 - abar(0.01) / abar(0.0), rel=1e-5)
    assert float(sched.betas[0]) == pytest.approx(6.3128e-4, rel=1e-4)
    assert float(sched.betas[-1]) == pytest.approx(0.999)  # capped by max_beta
    assert float(sched.alphas_cumprod[0]) == pytest.approx(0.99936873, rel=1e-6)


def test_linear_betas_equal_diffusers():
    sched = dif.make_schedule(100, "linear")
    ref = diffusers.DDPMScheduler(num_train_timesteps=100, beta_schedule="linear")
    np.testing.assert_allclose(np.asarray(sched.betas), ref.betas.numpy(), rtol=0, atol=1e-8)


def test_unknown_schedule_raises():
    with pytest.raises(ValueError, match="beta_schedule"):
        dif.make_schedule(100, "sigmoid")


def test_ddim_timesteps_equal_diffusers_leading():
    for n in (1, 3, 4, 8, 10):
        ref = _ddim_ref()
        ref.set_timesteps(n)
        np.testing.assert_array_equal(dif.ddim_timesteps(100, n), ref.timesteps.numpy())
    np.testing.assert_array_equal(dif.ddim_timesteps(100, 4), [75, 50, 25, 0])
    # IDDPM's respacing (the official code) agrees at n = 4 but strides by 13 at n = 8.
    np.testing.assert_array_equal(dif.ddim_timesteps(100, 4, "iddpm"), [75, 50, 25, 0])
    np.testing.assert_array_equal(dif.ddim_timesteps(100, 8, "iddpm"), np.arange(0, 100, 13)[::-1])
    with pytest.raises(ValueError, match="num_steps"):
        dif.ddim_timesteps(100, 0)


def test_ddim_timesteps_equal_diffusers_trailing():
    for n in (1, 3, 4, 8, 10):
        ref = _ddim_ref(timestep_spacing="trailing")
        ref.set_timesteps(n)
        np.testing.assert_array_equal(dif.ddim_timesteps(100, n, "trailing"), ref.timesteps.numpy())
    np.testing.assert_array_equal(dif.ddim_timesteps(100, 4, "trailing"), [99, 74, 49, 24])


def test_q_sample_closed_form():
    sched = dif.make_schedule(100)
    rng = np.random.default_rng(0)
    x0 = rng.normal(size=(3, 2, 7)).astype(np.float32)
    noise = rng.normal(size=(3, 2, 7)).astype(np.float32)
    t = np.array([0, 42, 99], np.int32)
    got = np.asarray(jax.jit(dif.q_sample)(sched, x0, t, noise))
    betas = np.asarray(dif.make_betas(100, "squaredcos_cap_v2"))
    abar = np.cumprod(1 - betas)[t][:, None, None]
    np.testing.assert_allclose(got, np.sqrt(abar) * x0 + np.sqrt(1 - abar) * noise, rtol=1e-5, atol=1e-6)
    ref = _ddim_ref().add_noise(torch.from_numpy(x0), torch.from_numpy(noise), torch.from_numpy(t).long())
    np.testing.assert_allclose(got, ref.numpy(), atol=1e-6)


def _fake_eps(x, t):
    return 0.3 * x + np.sin(t)


def test_ddim_loop_equals_diffusers_loop():
    sched = dif.make_schedule(100)
    rng = np.random.default_rng(1)
    x_T = rng.normal(size=(2, 1, 7)).astype(np.float32)

    def denoise(x, t):
        return 0.3 * x + jnp.sin(t.astype(jnp.float32))[:, None, None]

    got = jax.jit(lambda x: dif.sample(denoise, sched, x, 4, "ddim"))(x_T)

    ref = _ddim_ref()
    ref.set_timesteps(4)
    x = torch.from_numpy(x_T)
    for t in ref.timesteps:
        x = ref.step(torch.from_numpy(_fake_eps(x.numpy(), float(t))).float(), t, x, eta=0.0).prev_sample
    np.testing.assert_allclose(np.asarray(got), x.numpy(), atol=1e-5)
    # A non-trivial chain: the result moved away from the start.
    assert np.abs(np.asarray(got) - x_T).max() > 0.1


@pytest.mark.parametrize("prediction_type", ["sample", "v_prediction", "epsilon"])
@pytest.mark.parametrize("clip_sample, spacing", [(False, "leading"), (True, "leading"), (True, "trailing")])
def test_ddim_loop_equals_diffusers_for_each_prediction_type(prediction_type, clip_sample, spacing):
    sched = dif.make_schedule(100)
    x_T = np.random.default_rng(2).normal(size=(3, 2, 7)).astype(np.float32) * 1.5

    def denoise(x, t):  # outputs big enough that clipping x0 to [-1, 1] changes the chain
        return 0.3 * x + jnp.sin(t.astype(jnp.float32))[:, None, None]

    got = jax.jit(lambda x: dif.sample(denoise, sched, x, 4, "ddim", spacing=spacing, prediction_type=prediction_type,
                                       clip_sample=clip_sample))(x_T)
    ref = diffusers.DDIMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", timestep_spacing=spacing,
                                  clip_sample=clip_sample, prediction_type=prediction_type)
    ref.set_timesteps(4)
    x = torch.from_numpy(x_T)
    for t in ref.timesteps:
        x = ref.step(torch.from_numpy(_fake_eps(x.numpy(), float(t))).float(), t, x, eta=0.0).prev_sample
    np.testing.assert_allclose(np.asarray(got), x.numpy(), atol=1e-5)
    if clip_sample:  # the last step returns the clipped x0 estimate
        assert np.abs(np.asarray(got)).max() <= 1.0 + 1e-6


def test_training_targets_hand_formula_and_split_inverts_them():
    sched = dif.make_schedule(100)
    rng = np.random.default_rng(3)
    x0 = rng.uniform(-1, 1, (4, 2, 7)).astype(np.float32)
    eps = rng.normal(size=(4, 2, 7)).astype(np.float32)
    t = jnp.array([0, 25, 60, 99])
    a = np.cumprod(1 - np.minimum(1 - np.array([_alpha_bar(k + 1) / _alpha_bar(k) for k in range(100)]), 0.999))[[0, 25, 60, 99]]
    sa, sb = np.sqrt(a)[:, None, None], np.sqrt(1 - a)[:, None, None]
    x_t = dif.q_sample(sched, x0, t, eps)
    np.testing.assert_allclose(np.asarray(dif.training_target(sched, x0, eps, t, "v_prediction")), sa * eps - sb * x0,
                               atol=1e-5)
    np.testing.assert_array_equal(np.asarray(dif.training_target(sched, x0, eps, t, "sample")), x0)
    np.testing.assert_array_equal(np.asarray(dif.training_target(sched, x0, eps, t, "epsilon")), eps)
    for kind in dif.PREDICTION_TYPES:
        got_x0, got_eps = dif.split_prediction(sched, x_t, dif.training_target(sched, x0, eps, t, kind), t, kind)
        # t = 99 has abar ~ 4e-5, so an epsilon denoiser's x0 is ill-conditioned there: compare t < 99
        np.testing.assert_allclose(np.asarray(got_x0)[:3], x0[:3], atol=2e-3, err_msg=kind)
        np.testing.assert_allclose(np.asarray(got_eps), eps, atol=2e-3, err_msg=kind)
    with pytest.raises(ValueError, match="prediction_type"):
        dif.training_target(sched, x0, eps, t, "noise")


def _alpha_bar(step):
    return math.cos((step / 100 + 0.008) / 1.008 * math.pi / 2) ** 2


def test_ddim_final_alpha_option_matches_set_alpha_to_one_false():
    sched = dif.make_schedule(100, final_alpha_cumprod=None)
    x_t = np.linspace(-1, 1, 14, dtype=np.float32).reshape(2, 1, 7)
    eps = (0.5 * x_t).astype(np.float32)
    got = dif.ddim_step(sched, x_t, eps, 0, -1)
    ref = _ddim_ref(set_alpha_to_one=False)
    ref.set_timesteps(4)
    want = ref.step(torch.from_numpy(eps), 0, torch.from_numpy(x_t), eta=0.0).prev_sample
    np.testing.assert_allclose(np.asarray(got), want.numpy(), atol=1e-6)
    # With the default (1.0) the last step returns x0_hat itself.
    got_one = dif.ddim_step(dif.make_schedule(100), x_t, eps, 0, -1)
    np.testing.assert_allclose(np.asarray(got_one), np.asarray(dif.predict_x0(sched, x_t, eps, 0)), atol=1e-6)


@pytest.mark.parametrize("t", [99, 50, 1, 0])
def test_ddpm_step_mean_equals_diffusers_fixed_small(t):
    sched = dif.make_schedule(100)
    rng = np.random.default_rng(2)
    x_t = rng.normal(size=(2, 1, 7)).astype(np.float32)
    eps = rng.normal(size=(2, 1, 7)).astype(np.float32)
    got = dif.ddpm_step(sched, x_t, eps, jnp.full((2,), t), jnp.zeros_like(x_t))
    ref = diffusers.DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2",
                                  variance_type="fixed_small", clip_sample=False)
    want = ref.step(torch.from_numpy(eps), t, torch.from_numpy(x_t)).prev_sample  # diffusers adds noise at t > 0
    mean_ref = _diffusers_ddpm_mean(ref, eps, t, x_t)
    np.testing.assert_allclose(np.asarray(got), mean_ref, atol=2e-5)
    if t == 0:
        np.testing.assert_allclose(np.asarray(got), want.numpy(), atol=2e-5)
    # Variance equals diffusers' fixed-small variance.
    _, var = dif.ddpm_posterior(sched, x_t, eps, t)
    want_var = float(ref._get_variance(t)) if t > 0 else 0.0
    assert float(np.max(var)) == pytest.approx(want_var, rel=1e-4, abs=1e-12)


def _diffusers_ddpm_mean(ref, eps, t, x_t):
    """diffusers' step with the noise term removed: run it with a generator whose noise we cancel."""
    g = torch.Generator().manual_seed(0)
    out = ref.step(torch.from_numpy(eps), t, torch.from_numpy(x_t), generator=g).prev_sample.numpy()
    if t == 0:
        return out
    g = torch.Generator().manual_seed(0)
    z = diffusers.utils.torch_utils.randn_tensor(x_t.shape, generator=g, dtype=torch.float32).numpy()
    return out - np.sqrt(float(ref._get_variance(t))) * z


def test_ddpm_sampler_full_chain_is_deterministic_given_rng_and_finite():
    sched = dif.make_schedule(100)
    x_T = jnp.ones((2, 1, 7))
    run = jax.jit(lambda x, k: dif.sample(lambda y, t: 0.1 * y, sched, x, 100, "ddpm", k))
    a = run(x_T, jax.random.key(0))
    b = run(x_T, jax.random.key(0))
    c = run(x_T, jax.random.key(1))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.isfinite(np.asarray(a)).all()
    assert np.abs(np.asarray(a) - np.asarray(c)).max() > 1e-3
    with pytest.raises(ValueError, match="rng"):
        dif.sample(lambda y, t: y, sched, x_T, 4, "ddpm")
    with pytest.raises(ValueError, match="method"):
        dif.sample(lambda y, t: y, sched, x_T, 4, "euler")


def test_epsilon_loss_mask():
    pred = jnp.array([[[1.0, 1.0], [3.0, 3.0]]])
    eps = jnp.zeros((1, 2, 2))
    assert float(dif.epsilon_loss(pred, eps)) == pytest.approx(5.0)
    assert float(dif.epsilon_loss(pred, eps, jnp.array([[True, False]]))) == pytest.approx(1.0)
    assert float(dif.epsilon_loss(pred, eps, jnp.array([[False, False]]))) == 0.0
    with pytest.raises(ValueError, match="mask shape"):
        dif.epsilon_loss(pred, eps, jnp.ones((2, 2), bool))
