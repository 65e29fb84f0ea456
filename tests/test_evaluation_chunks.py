"""Action chunks in the evaluation harnesses: k actions per policy call, executed in order.

A point-mass stand-in for the rig (position += action[0] per control step) makes the executed
action sequence readable from the outcome: ``progress`` is the final position, so a chunk
executed out of order, twice, or past the horizon changes the number.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mla_jax.evaluation import rollout


class PointMassEnv:
    """reset/step/success/progress with the rig's signatures; the state is a dict of scalars."""

    episode_length = 7
    target = 10.0

    def reset(self, key):
        del key
        return {"pos": jnp.zeros((), jnp.float32), "step": jnp.zeros((), jnp.int32)}

    def step(self, state, action):
        return {"pos": state["pos"] + action[0], "step": state["step"] + 1}

    def success(self, state):
        return state["pos"] >= self.target

    def progress(self, state):
        return state["pos"]


def schedule_controller(k: int) -> rollout.Controller:
    """Plans the actions t + 1 for the next k steps t (read from the state's step counter)."""

    def act(carry, states, rig, key):
        del rig, key
        t = states["step"][:, None] + jnp.arange(k)[None]
        actions = jnp.zeros(t.shape + (7,), jnp.float32).at[..., 0].set(t + 1.0)
        return (actions[:, 0] if k == 1 else actions), carry

    return rollout.Controller(init=lambda b: None, act=act, observes=False, actions_per_call=k)


@pytest.mark.parametrize("k", [1, 3, 7, 8])
def test_chunks_execute_in_order_and_stop_at_the_horizon(k):
    env = PointMassEnv()
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    fused = rollout.make_fused_evaluation(env, schedule_controller(k))(keys, jax.random.PRNGKey(1))
    # 1 + 2 + ... + 7 = 28 whatever k (k = 8 covers the episode with one call, one step unused)
    np.testing.assert_allclose(np.asarray(fused.progress), [28.0, 28.0])
    # positions 1, 3, 6, 10: the target is first reached after 4 steps
    np.testing.assert_array_equal(np.asarray(fused.length), [4, 4])
    assert np.asarray(fused.success).all()
    loop = rollout.make_python_loop(env, schedule_controller(k))(keys, jax.random.PRNGKey(1))
    np.testing.assert_allclose(loop.progress, [28.0, 28.0])
    np.testing.assert_array_equal(loop.length, [4, 4])


def test_the_policy_is_called_once_per_chunk():
    env = PointMassEnv()
    calls = []
    base = schedule_controller(3)

    def counting_act(carry, states, rig, key):
        calls.append(1)  # Python side effect: counts calls of the eager loop
        return base.act(carry, states, rig, key)

    controller = rollout.Controller(init=lambda b: None, act=counting_act, observes=False, actions_per_call=3)
    with jax.disable_jit():
        rollout.make_python_loop(env, controller)(jax.random.split(jax.random.PRNGKey(0), 1), jax.random.PRNGKey(1))
    assert len(calls) == 3  # steps 0, 3, 6 of 7


def test_wrong_chunk_shape_is_refused():
    controller = rollout.Controller(init=lambda b: None, observes=False, actions_per_call=4,
                                    act=lambda c, s, o, k: (jnp.zeros((2, 3, 7)), c))
    with pytest.raises(ValueError, match=r"shape \(2, 3, 7\).*\[B, 4, A\*7\]"):
        controller.chunk(None, None, None, None)
    with pytest.raises(ValueError, match="actions_per_call"):
        rollout.Controller(init=lambda b: None, act=lambda *a: None, actions_per_call=0)


def test_execute_steps_default_and_bounds():
    assert rollout.resolve_execute_steps(0, 8) == 4
    assert rollout.resolve_execute_steps(None, 1) == 1
    assert rollout.resolve_execute_steps(8, 8) == 8
    with pytest.raises(ValueError, match=r"execute_steps=9 must be in \[1, action_horizon=8\]"):
        rollout.resolve_execute_steps(9, 8)


def test_ensemble_chunks_blends_the_previous_prediction_of_each_step():
    # H = 6, k = 2: the previous call's actions 2, 3 predicted the steps this call executes.
    chunk = jnp.arange(6, dtype=jnp.float32)[None, :, None] * jnp.ones((2, 1, 1))  # 0..5
    previous = 10.0 + jnp.arange(6, dtype=jnp.float32)[None, :, None] * jnp.ones((2, 1, 1))  # 10..15
    executed, (carry, has) = rollout.ensemble_chunks(chunk, previous, jnp.array([True, False]), 2, 0.25)
    # row 0: 0.75 * [0, 1] + 0.25 * [12, 13] = [3, 4]; row 1 (no previous chunk): [0, 1]
    np.testing.assert_allclose(executed[:, :, 0], [[3.0, 4.0], [0.0, 1.0]])
    np.testing.assert_allclose(carry, chunk)
    assert has.tolist() == [True, True]
    # k = 5 > H - k = 1: only the first executed step has a previous prediction (previous[5])
    executed, _ = rollout.ensemble_chunks(chunk, previous, jnp.array([True, True]), 5, 0.5)
    np.testing.assert_allclose(executed[0, :, 0], [7.5, 1.0, 2.0, 3.0, 4.0])
