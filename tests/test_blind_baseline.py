"""The blind-denoiser baseline against posteriors worked by hand."""
import numpy as np

from mla_jax.model.diffusion import make_schedule
from mla_jax.training.blind_baseline import blind_denoiser_mse

SCHEDULE = make_schedule(100, "squaredcos_cap_v2")


def test_a_single_reference_chunk_is_denoised_exactly():
    a = np.array([[0.3, -0.7, 0.1]], np.float32)
    # the posterior mean is a itself, so eps_hat = (x_t - s a) / n = eps for x_0 = a
    assert blind_denoiser_mse(a, np.repeat(a, 64, 0), SCHEDULE) < 1e-8


def test_two_symmetric_chunks_follow_the_tanh_posterior():
    # reference {+1, -1} in 1-D: E[a | x_t] = tanh(s x_t / n^2); x_0 = +1
    ref = np.array([[1.0], [-1.0]], np.float32)
    held = np.ones((4096, 1), np.float32)
    got = blind_denoiser_mse(ref, held, SCHEDULE, seed=3)
    import jax

    key_t, key_e = jax.random.split(jax.random.PRNGKey(3))
    t = np.asarray(jax.random.randint(key_t, (4096,), 0, 100))
    eps = np.asarray(jax.random.normal(key_e, (4096, 1)))[:, 0]
    s = np.asarray(SCHEDULE.sqrt_alphas_cumprod)[t]
    n = np.asarray(SCHEDULE.sqrt_one_minus_alphas_cumprod)[t]
    xt = s + n * eps
    eps_hat = (xt - s * np.tanh(s * xt / n**2)) / n
    want = np.mean((eps_hat - eps) ** 2)
    np.testing.assert_allclose(got, want, rtol=1e-4)
    assert 0.0 < got < 1.0  # better than predicting zero (MSE 1), worse than knowing the chunk
    # on the clean chunk (a sample-predicting policy's loss): the posterior mean against x_0 = +1
    got_x0 = blind_denoiser_mse(ref, held, SCHEDULE, seed=3, prediction_type="sample")
    np.testing.assert_allclose(got_x0, np.mean((np.tanh(s * xt / n**2) - 1.0) ** 2), rtol=1e-4)
