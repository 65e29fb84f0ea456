"""The auxiliary object-position loss: its target (the pipeline), its head and its gradient."""
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mla_jax.data.errors import DataError
from mla_jax.data.normalization import Bounds, DatasetStatistics
from mla_jax.data.samples import object_positions
from mla_jax.model.heads import ObjectPositionHead
from mla_jax.training.config import default_config, model_config
from mla_jax.training.data import synthetic_batch
from mla_jax.training.objective import build_modules, compute_losses
from mla_jax.training.state import init_params


def test_target_is_the_object_xyz_in_the_normalized_state_units():
    # two objects: xyz + quaternion each; state bounds x in [0, 1], y in [-1, 1], z in [0, 0.5]
    pose = np.zeros((3, 14), np.float32)
    pose[:, 0:3] = [0.25, 0.5, 0.1]
    pose[:, 7:10] = [1.5, -1.0, 0.0]  # outside x's range: not clipped
    ep = types.SimpleNamespace(object_pose=pose, dataset="d", episode_id="e0")
    lo = np.array([0, -1, 0, 0, 0, 0, 0], np.float32)
    hi = np.array([1, 1, 0.5, 1, 1, 1, 1], np.float32)
    state = Bounds(q01=lo, q99=hi, mean=lo, std=hi, mask=np.ones(7, bool), low=lo, high=hi)
    stats = DatasetStatistics(action=state, state=state, num_transitions=3, num_episodes=1)
    out = object_positions(ep, np.array([0, 2]), stats)
    assert out.shape == (2, 2, 3) and out.dtype == np.float32
    # 2 (x - lo) / (hi - lo) - 1, worked by hand
    np.testing.assert_allclose(out[0], [[-0.5, 0.5, -0.6], [2.0, -1.0, -1.0]], atol=1e-6)
    with pytest.raises(DataError, match="observation/object_pose"):
        object_positions(types.SimpleNamespace(object_pose=None, dataset="d", episode_id="e0"), np.array([0]), stats)


def test_head_ignores_masked_tokens():
    head = ObjectPositionHead(num_objects=2, hidden_dim=16)
    hidden = jax.random.normal(jax.random.PRNGKey(0), (3, 5, 8))
    mask = jnp.array([[True, True, False, True, False]] * 3)
    params = head.init(jax.random.PRNGKey(1), hidden, mask)
    out = head.apply(params, hidden, mask)
    changed = hidden.at[:, 2].set(100.0).at[:, 4].set(-7.0)
    assert out.shape == (3, 2, 3)
    np.testing.assert_allclose(head.apply(params, changed, mask), out, atol=1e-6)
    assert not np.allclose(head.apply(params, hidden.at[:, 0].set(3.0), mask), out)


def _modules(weight):
    c = default_config("sft")
    c.model.preset, c.loss.diffusion_repeats, c.loss.contrastive_weight = "tiny", 2, 0.0
    c.loss.object_position_weight, c.loss.num_objects = weight, 2
    model = model_config(c)
    return c, model, build_modules(c, model)


def test_loss_reaches_the_perception_tokenizers():
    c, model, modules = _modules(1.0)
    batch = jax.tree.map(jnp.asarray, synthetic_batch(model, 4, 0, 0, future=False, num_objects=2))
    params = init_params(modules, jax.random.PRNGKey(0), batch)
    assert params["object_head"]["queries"].shape == (2, model.d_model)

    def object_loss(p):
        return compute_losses(modules, p, batch, jax.random.PRNGKey(1))[1]["object_position"]

    value, grads = jax.value_and_grad(object_loss)(params)
    assert 0.0 < float(value) < 10.0
    # the target teaches the perception path: point and image tokenizers get a gradient
    for name in ("point_tokenizer", "image_tokenizer"):
        norm = sum(float(jnp.sum(jnp.square(g))) for g in jax.tree.leaves(grads["policy"][name]))
        assert norm > 0.0, name
    # total = diffusion + weight * object term
    total, metrics = compute_losses(modules, params, batch, jax.random.PRNGKey(1))
    np.testing.assert_allclose(float(total), float(metrics["diffusion"] + metrics["object_position"]), rtol=1e-5)


def test_missing_target_and_bad_config_are_reported():
    c, model, modules = _modules(1.0)
    batch = jax.tree.map(jnp.asarray, synthetic_batch(model, 2, 0, 0, future=False))
    params = init_params(modules, jax.random.PRNGKey(0), batch)
    with pytest.raises(ValueError, match=r"batch.object_position f32\[B, 2, 3\]"):
        compute_losses(modules, params, batch, jax.random.PRNGKey(1))
    c.loss.num_objects = 0
    with pytest.raises(ValueError, match="config.loss.num_objects"):
        build_modules(c, model)
