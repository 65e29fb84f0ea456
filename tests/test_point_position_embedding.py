"""The point tokens' centre embedding (MLAConfig.point_position_embedding): features and wiring."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mla_jax.model.config import mla_config
from mla_jax.model.policy import MLAPolicy, fourier_features, init_policy, random_observation


def test_fourier_features_worked_by_hand():
    x = jnp.array([[0.25, -0.5, 0.0]])  # u = x / 0.5 = (0.5, -1, 0)
    f = np.asarray(fourier_features(x, 0.5, 2))[0]
    assert f.shape == (3 * (1 + 2 * 2),)
    u = np.array([0.5, -1.0, 0.0])
    want = np.concatenate([u, np.sin(np.pi * u), np.sin(2 * np.pi * u), np.cos(np.pi * u), np.cos(2 * np.pi * u)])
    np.testing.assert_allclose(f, want, atol=1e-6)
    assert math.isclose(f[3], 1.0, abs_tol=1e-6)  # sin(pi / 2)


def _outputs(frame: str, obs):
    config = mla_config("tiny", point_position_embedding=frame, action_horizon=2)
    params = init_policy(config, jax.random.PRNGKey(0))
    # the embedder's last layer starts near zero: scale it so that its effect is plain to see
    if frame != "none":
        params = jax.tree_util.tree_map_with_path(
            lambda path, x: x * 50.0 if "point_position_embedder" in jax.tree_util.keystr(path) else x, params)
    model = MLAPolicy(config)
    noisy = jnp.zeros((obs.image.shape[0], 2, config.action_dim))
    t = jnp.full((obs.image.shape[0],), 10, jnp.int32)
    # the final layer's output starts at zero: compare the backbone's last hidden states
    return params, model.apply(params, obs, noisy, t).last_hidden


def test_hand_frame_embedding_reads_the_fingertips_and_is_off_by_default():
    config = mla_config("tiny", action_horizon=2)
    obs = random_observation(config, 2, seed=3)
    moved = obs.replace(fingertip_pos=obs.fingertip_pos + jnp.array([0.05, -0.02, 0.03]))

    params, base = _outputs("none", obs)
    assert "point_position_embedder" not in params["params"]
    np.testing.assert_allclose(_outputs("none", moved)[1], base, atol=1e-6)  # the paper's tokenizer ignores them

    params, hand = _outputs("hand", obs)
    assert params["params"]["point_position_embedder"]["fc1"]["kernel"].shape[0] == 3 * (1 + 2 * 6)
    assert float(jnp.max(jnp.abs(_outputs("hand", moved)[1] - hand))) > 1e-4
    # 'world' embeds the centres themselves: moving the hand alone changes nothing
    _, world = _outputs("world", obs)
    np.testing.assert_allclose(_outputs("world", moved)[1], world, atol=1e-6)


def test_unknown_frame_is_rejected_with_the_choices():
    with pytest.raises(ValueError, match=r"point_position_embedding='camera'.*\('none', 'world', 'hand'\)"):
        mla_config("tiny", point_position_embedding="camera")
