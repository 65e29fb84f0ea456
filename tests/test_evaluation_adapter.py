"""The evaluator's rig -> model observation transform agrees with the training data path."""
import jax
import jax.numpy as jnp
import numpy as np

from mla_jax.data.normalization import Bounds, normalize, unnormalize
from mla_jax.data.pointcloud import resample, resize_intrinsics
from mla_jax.evaluation.rollout import rig_to_model_observation
from mla_jax.geometry import project_points
from mla_jax.model.config import mla_config
from mla_jax.sim.env import RigObservation


def _rig_batch(rng, b=2, hw=64, n=256):
    k = np.array([[70.0, 0, (hw - 1) / 2], [0, 70.0, (hw - 1) / 2], [0, 0, 1]], np.float32)
    ext = np.eye(4, dtype=np.float32)
    ext[2, 3] = 1.0
    return RigObservation(
        image=jnp.asarray(rng.integers(0, 256, (b, hw, hw, 3)), jnp.uint8),
        wrist_image=jnp.zeros((b, hw, hw, 3), jnp.uint8),
        depth=jnp.ones((b, hw, hw), jnp.float32),
        point_cloud=jnp.asarray(rng.normal(size=(b, n, 3)), jnp.float32),
        num_valid_points=jnp.full((b,), n, jnp.int32),
        tactile=jnp.asarray(rng.uniform(0, 3, (b, 1, 12)), jnp.float32),
        state=jnp.asarray(rng.normal(size=(b, 7)), jnp.float32),
        joint_pos=jnp.zeros((b, 9)),
        joint_vel=jnp.zeros((b, 9)),
        fingertip_pos=jnp.zeros((b, 1, 3)),
        intrinsics=jnp.broadcast_to(jnp.asarray(k), (b, 3, 3)),
        extrinsics=jnp.broadcast_to(jnp.asarray(ext), (b, 4, 4)),
        object_pose=jnp.zeros((b, 14)),
    )


def _bounds(rng, dim=7):
    x = rng.normal(size=(500, dim)).astype(np.float32)
    return Bounds.from_samples(x)


def test_adapter_matches_training_transforms():
    rng = np.random.default_rng(0)
    cfg = mla_config("tiny")
    rig = _rig_batch(rng)
    bounds = _bounds(rng)
    tokens = jnp.zeros((2, cfg.max_text_len), jnp.int32)
    mask = jnp.ones((2, cfg.max_text_len), bool)
    obs = rig_to_model_observation(rig, tokens, mask, cfg, bounds)

    assert obs.image.shape == (2, cfg.image_size, cfg.image_size, 3)
    assert float(obs.image.min()) >= 0.0 and float(obs.image.max()) <= 1.0
    # state: the same q01/q99 normalization as the data pipeline (numpy), gripper untouched
    np.testing.assert_allclose(np.asarray(obs.state), normalize(np.asarray(rig.state), bounds), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(obs.state)[:, 6], np.asarray(rig.state)[:, 6])
    # point cloud: FPS to the model's size picks the same points as the pipeline's numpy FPS
    for i in range(2):
        expected, present = resample(np.asarray(rig.point_cloud[i]), cfg.num_points)
        assert present
        np.testing.assert_allclose(np.asarray(obs.point_cloud[i]), expected, atol=1e-6)
    # intrinsics follow the resize: a point keeps its place relative to the image (pixel origin at
    # the top-left corner, as in mla_jax.geometry), so its pixel coordinates scale with the size
    point = jnp.asarray([[[0.05, -0.02, 0.0]]] * 2, jnp.float32)
    uv_full, _, _ = project_points(point, rig.intrinsics, rig.extrinsics, (64, 64))
    uv_small, _, _ = project_points(point, obs.intrinsics, obs.extrinsics, (cfg.image_size,) * 2)
    scale = cfg.image_size / 64
    np.testing.assert_allclose(np.asarray(uv_small), np.asarray(uv_full) * scale, atol=1e-4)
    expected_k = resize_intrinsics(np.asarray(rig.intrinsics), (64, 64), (cfg.image_size,) * 2)
    np.testing.assert_allclose(np.asarray(obs.intrinsics), expected_k, rtol=1e-6)
    assert bool(obs.image_present.all()) and bool(obs.tactile_present.all())


def test_normalization_of_jax_arrays_equals_numpy_inside_jit():
    rng = np.random.default_rng(1)
    bounds = _bounds(rng, 14)
    x = rng.uniform(-3, 3, (8, 14)).astype(np.float32)
    np.testing.assert_allclose(np.asarray(jax.jit(lambda v: normalize(v, bounds))(jnp.asarray(x))), normalize(x, bounds), atol=1e-6)
    y = rng.uniform(-1, 1, (8, 14)).astype(np.float32)
    np.testing.assert_allclose(np.asarray(jax.jit(lambda v: unnormalize(v, bounds))(jnp.asarray(y))), unnormalize(y, bounds), atol=1e-5)


def test_adapter_withholds_what_the_policy_was_not_trained_on():
    """A policy trained without tactile gets tactile zeroed and masked, as in its training batches."""
    rng = np.random.default_rng(2)
    cfg = mla_config("tiny")
    rig = _rig_batch(rng)
    tokens = jnp.zeros((2, cfg.max_text_len), jnp.int32)
    mask = jnp.ones((2, cfg.max_text_len), bool)
    full = rig_to_model_observation(rig, tokens, mask, cfg, None)
    blind = rig_to_model_observation(rig, tokens, mask, cfg, None, inputs=("image", "point_cloud", "state"))
    assert float(jnp.abs(full.tactile).sum()) > 0 and bool(full.tactile_present.all())
    assert float(jnp.abs(blind.tactile).sum()) == 0.0 and not bool(blind.tactile_present.any())
    np.testing.assert_array_equal(np.asarray(blind.image), np.asarray(full.image))
    assert bool(blind.point_cloud_present.all()) and bool(blind.state_present.all())


def test_adapter_feeds_the_wrist_camera_only_to_a_policy_that_reads_it():
    rng = np.random.default_rng(3)
    rig = _rig_batch(rng, hw=56)
    rig = rig.replace(wrist_image=jnp.asarray(rng.integers(0, 256, rig.image.shape), jnp.uint8))
    tokens, mask = jnp.zeros((2, 24), jnp.int32), jnp.ones((2, 24), bool)
    wrist_cfg = mla_config("tiny", modalities=("image", "wrist_image", "state"))
    obs = rig_to_model_observation(rig, tokens, mask, wrist_cfg, None)
    expected = jax.image.resize(rig.wrist_image.astype(jnp.float32) / 255.0, (2, 28, 28, 3), "bilinear")
    np.testing.assert_allclose(np.asarray(obs.wrist_image), np.asarray(expected), atol=1e-6)
    assert np.asarray(obs.wrist_image_present).all()
    # withheld (a policy trained without it): zeros and absent, like any other input
    held = rig_to_model_observation(rig, tokens, mask, wrist_cfg, None, inputs=("image", "state"))
    assert not np.asarray(held.wrist_image).any() and not np.asarray(held.wrist_image_present).any()
    plain = rig_to_model_observation(rig, tokens, mask, mla_config("tiny"), None)
    assert plain.wrist_image.shape == (2, 1, 1, 3) and not np.asarray(plain.wrist_image_present).any()
