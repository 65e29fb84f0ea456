"""Training-time augmentation: the image shift keeps the camera model true, jitter has its scale."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mla_jax.errors import ConfigError
from mla_jax.geometry.camera import project_points
from mla_jax.training.augment import AugmentConfig, augment_observation, shift_images
from mla_jax.training.config import default_config, validate


def _camera(b, h, w):
    k = np.array([[50.0, 0, w / 2], [0, 50.0, h / 2], [0, 0, 1]], np.float32)
    return jnp.asarray(np.tile(k, (b, 1, 1))), jnp.asarray(np.tile(np.eye(4, dtype=np.float32), (b, 1, 1)))


def test_shifted_image_and_intrinsics_still_agree_on_where_a_point_is():
    b, h, w, pad = 16, 20, 24, 3
    intrinsics, extrinsics = _camera(b, h, w)
    # one world point per sample, seen at pixel (row 9, column 13) by the original camera
    row, col = 9, 13
    point = np.array([(col + 0.5 - w / 2) / 50.0, (row + 0.5 - h / 2) / 50.0, 1.0], np.float32)
    points = jnp.asarray(np.tile(point, (b, 1, 1)))
    image = np.zeros((b, h, w, 3), np.float32)
    image[:, row, col] = 1.0
    shifted, new_k = shift_images(jax.random.PRNGKey(0), jnp.asarray(image), intrinsics, pad)
    assert shifted.shape == image.shape and new_k.shape == intrinsics.shape
    uv, _, valid = project_points(points, new_k, extrinsics, (h, w))
    moves = set()
    for i in range(b):
        r, c = np.argwhere(np.asarray(shifted[i, ..., 0]) == 1.0)[0]
        moves.add((r - row, c - col))
        assert abs(r - row) <= pad and abs(c - col) <= pad
        # the bright pixel is where the shifted camera projects the point (its centre, +0.5)
        np.testing.assert_allclose(np.asarray(uv[i, 0]), [c + 0.5, r + 0.5], atol=1e-4)
        assert bool(valid[i, 0])
    assert len(moves) > 4  # offsets differ across the batch
    # focal lengths untouched
    np.testing.assert_array_equal(np.asarray(new_k[:, 0, 0]), np.asarray(intrinsics[:, 0, 0]))


def test_border_pixels_are_replicated_not_zeroed():
    image = jnp.ones((8, 6, 6, 3), jnp.float32) * 0.7
    intrinsics, _ = _camera(8, 6, 6)
    shifted, _ = shift_images(jax.random.PRNGKey(1), image, intrinsics, 2)
    np.testing.assert_allclose(np.asarray(shifted), 0.7)


def _observation(b=64, n=128):
    from mla_jax.types import Observation

    intrinsics, extrinsics = _camera(b, 16, 16)
    return Observation(
        image=jnp.zeros((b, 16, 16, 3)), wrist_image=jnp.zeros((b, 1, 1, 3)), point_cloud=jnp.zeros((b, n, 3)),
        tactile=jnp.zeros((b, 1, 12)),
        state=jnp.zeros((b, 8)), text_tokens=jnp.zeros((b, 4), jnp.int32), text_mask=jnp.ones((b, 4), bool),
        intrinsics=intrinsics, extrinsics=extrinsics, fingertip_pos=jnp.zeros((b, 1, 3)),
        image_present=jnp.ones(b, bool), wrist_image_present=jnp.zeros(b, bool), point_cloud_present=jnp.ones(b, bool),
        tactile_present=jnp.ones(b, bool), state_present=jnp.ones(b, bool))


def test_jitter_and_state_noise_have_their_standard_deviation_and_off_is_identity():
    obs = _observation()
    same = augment_observation(jax.random.PRNGKey(0), obs, AugmentConfig())
    assert same is obs
    out = augment_observation(jax.random.PRNGKey(0), obs, AugmentConfig(point_jitter=0.002, state_noise=0.05))
    assert abs(float(jnp.std(out.point_cloud)) - 0.002) < 1e-4
    assert abs(float(jnp.std(out.state)) - 0.05) < 3e-3
    np.testing.assert_array_equal(np.asarray(out.image), np.asarray(obs.image))  # not asked for
    np.testing.assert_array_equal(np.asarray(out.tactile), np.asarray(obs.tactile))


def test_bad_settings_name_the_key():
    c = default_config("sft")
    c.augment.image_shift = -2  # (ml_collections itself refuses a float here)
    with pytest.raises(ConfigError, match="config.augment.image_shift"):
        validate(c)
    c.augment.image_shift = 4
    c.augment.point_jitter = -0.1
    with pytest.raises(ConfigError, match="config.augment.point_jitter"):
        validate(c)
    c.augment.point_jitter = 0.002
    validate(c)


def test_the_wrist_camera_gets_its_own_shift_and_the_placeholder_none():
    rng = np.random.default_rng(0)
    obs = _observation(b=16)
    image = jnp.asarray(rng.uniform(size=(16, 16, 16, 3)), jnp.float32)
    shifted = augment_observation(jax.random.PRNGKey(0), obs.replace(image=image), AugmentConfig(image_shift=3))
    assert shifted.wrist_image.shape == (16, 1, 1, 3)  # the absent placeholder passes through
    both = augment_observation(jax.random.PRNGKey(0), obs.replace(image=image, wrist_image=image),
                               AugmentConfig(image_shift=3))
    np.testing.assert_array_equal(np.asarray(both.image), np.asarray(shifted.image))  # the main camera's draw kept
    assert not np.array_equal(np.asarray(both.wrist_image), np.asarray(image))
    assert not np.array_equal(np.asarray(both.wrist_image), np.asarray(both.image))  # an independent shift
