"""Environment batches split over devices (mla_jax.sim.batching): same rows as one device.

The suite runs with 4 fake CPU devices (conftest) and MLA_JAX_ENV_DEVICES=1; these tests pass
devices explicitly.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mla_jax.evaluation import rollout
from mla_jax.model import diffusion
from mla_jax.sim import batching
from mla_jax.sim.env import make_env, make_rollout
from mla_jax.sim.scene import GeomSpec, ObjectSpec
from mla_jax.sim.task_api import FreeTask

pytestmark = pytest.mark.skipif(jax.device_count() < 2, reason="needs the fake CPU devices from conftest")


def _rowwise(x, y, scale):
    # row i of the output depends on row i of x and y only; every leaf keeps the batch axis
    return {"sum": x + y["b"] * scale, "norm": jnp.sum(x * x, axis=-1)}


@pytest.mark.parametrize("rows", [1, 3, 4, 7])
def test_rows_split_over_devices_equal_one_device(rows):
    x = jnp.arange(rows * 3, dtype=jnp.float32).reshape(rows, 3)
    y = {"b": jnp.linspace(-1.0, 1.0, rows * 3).reshape(rows, 3)}
    expected = _rowwise(x, y, 2.0)  # worked by hand: x + 2 y, |x|^2
    np.testing.assert_allclose(expected["norm"], (np.asarray(x) ** 2).sum(-1))
    out = batching.shard_envs(_rowwise, 2, devices=jax.devices()[:2])(x, y, 2.0)
    np.testing.assert_array_equal(out["sum"], expected["sum"])
    np.testing.assert_array_equal(out["norm"], expected["norm"])
    assert out["sum"].shape == (rows, 3)
    assert out["sum"].sharding.device_set == {jax.devices()[0]}  # gathered where the next jit runs


def test_large_batches_run_as_equal_calls_of_at_most_max_per_device():
    seen = []

    def spy(x):
        seen.append(x.shape[0])  # traced once per distinct call shape
        return x * 3

    run = batching.shard_envs(spy, 1, devices=jax.devices()[:2], max_per_device=2)
    out = run(jnp.arange(11.0))
    np.testing.assert_array_equal(out, 3 * np.arange(11.0))
    # 11 rows, 2 devices x 2 rows per call: 3 equal calls of 4 rows (padded), 2 rows a device
    assert seen == [2]


def test_bad_batches_are_named():
    run = batching.shard_envs(lambda a, b: a + b, 2, devices=jax.devices()[:2])
    with pytest.raises(ValueError, match="one leading"):
        run(jnp.zeros((3, 2)), jnp.zeros((4, 2)))


def test_env_device_limit_from_the_environment(monkeypatch):
    monkeypatch.setenv("MLA_JAX_ENV_DEVICES", "2")
    assert batching.env_devices() == jax.local_devices()[:2]
    monkeypatch.setenv("MLA_JAX_ENV_DEVICES", "two")
    with pytest.raises(ValueError, match="MLA_JAX_ENV_DEVICES='two'"):
        batching.env_devices()


def test_per_row_keys_make_each_rows_noise_its_own():
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    both = diffusion.gaussian(keys, (4, 5))
    alone = diffusion.gaussian(keys[2:3], (1, 5))
    np.testing.assert_array_equal(both[2:3], alone)
    np.testing.assert_array_equal(both[1], jax.random.normal(keys[1], (5,)))
    with pytest.raises(ValueError, match="per-row keys"):
        diffusion.gaussian(keys, (3, 5))


def _sorted_points(clouds):  # f32[B, T, N, 3] -> each cloud's rows sorted
    c = np.round(np.asarray(clouds), 4)
    return np.stack([np.stack([p[np.lexsort(p.T[::-1])] for p in row]) for row in c])


@pytest.fixture(scope="module")
def cube_env():
    cube = ObjectSpec("cube", [GeomSpec("box", (0.02, 0.02, 0.02), mass=0.1)], pos=(0.5, 0.0, 0.02))
    return make_env(FreeTask([cube], episode_length=3))


def test_rendered_rollouts_split_over_devices_equal_one_device(cube_env):
    env = cube_env
    push = jnp.zeros((env.action_dim,)).at[0].set(0.02).at[6].set(1.0)
    policy = lambda state, obs: push * (1.0 + state.step.astype(jnp.float32))
    keys = jax.random.split(jax.random.PRNGKey(0), 3)  # 3 rows on 2 devices: one padded row
    one_final, one = make_rollout(env, policy, 3, devices=jax.devices()[:1])(keys)
    two_final, two = make_rollout(env, policy, 3, devices=jax.devices()[:2])(keys)
    # equal up to float rounding: the two programs vectorize 3 and 2 rows differently
    np.testing.assert_allclose(one.observation.image, two.observation.image, atol=1)
    # the same points; FPS may pick equidistant ones in another order
    np.testing.assert_allclose(_sorted_points(one.observation.point_cloud), _sorted_points(two.observation.point_cloud),
                               atol=1e-5)
    np.testing.assert_allclose(one.action, two.action, atol=1e-6)
    np.testing.assert_allclose(one_final.data.qpos, two_final.data.qpos, atol=1e-5)
    assert np.ptp(np.asarray(one.observation.state)[:, :, 0]) > 0.01  # the arm moved


class _JointTask(FreeTask):
    """FreeTask whose progress is the first arm joint's angle: an outcome the actions move."""

    def progress(self, info, data):
        return data.qpos[0]


def test_fused_evaluation_of_a_sampling_policy_is_the_same_on_two_devices():
    env = make_env(_JointTask(episode_length=4))

    def act(carry, states, rig, keys):  # noise from each environment's own key
        del rig
        return 0.03 * diffusion.gaussian(keys, (keys.shape[0], env.action_dim)), carry

    controller = rollout.Controller(init=lambda b: None, act=act, observes=False)
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    policy_key = jax.random.PRNGKey(5)
    one = rollout.make_fused_evaluation(env, controller, devices=jax.devices()[:1])(keys, policy_key)
    two = rollout.make_fused_evaluation(env, controller, devices=jax.devices()[:2])(keys, policy_key)
    np.testing.assert_allclose(one.progress, two.progress, atol=1e-5)
    assert np.ptp(np.asarray(one.progress)) > 1e-3  # each environment drew its own noise
