"""Expert takeover of a policy's episodes (mla_jax.sim.takeover): recovery demonstrations."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mla_jax.evaluation.rollout import Controller
from mla_jax.sim import env as env_lib, experts, takeover
from mla_jax.sim.tasks import get_task


def test_cut_keeps_the_expert_part_up_to_done():
    done = 3
    phase = np.array([-1, -1, 0, 1, 2, 3, 3])
    success = np.array([0, 0, 0, 0, 0, 1, 1], bool)
    assert takeover.cut_takeover_episode(phase, success, 2, done) == (2, 6)  # frames 2..5, the first 'done' kept
    # the expert never got to done with success: nothing to keep
    assert takeover.cut_takeover_episode(phase, np.zeros(7, bool), 2, done) is None
    # the policy had already succeeded before the takeover: nothing to learn from it
    assert takeover.cut_takeover_episode(phase, np.array([0, 1, 1, 1, 1, 1, 1], bool), 2, done) is None
    # a takeover at or past the horizon
    assert takeover.cut_takeover_episode(phase, success, 7, done) is None
    assert takeover.dataset_name("press_stamp") == "mla_rig_press_stamp_takeover"


@pytest.mark.slow  # two rollout compiles (one rendering every step), ~4 min on 2 cores
def test_takeover_hands_over_to_the_expert_where_asked_and_resumes_a_held_stamp():
    env = env_lib.make_env(get_task("press_stamp"))
    expert = experts.make_expert(env)
    still = jnp.array([0, 0, 0, 0, 0, 0, 1.0], jnp.float32)  # hold the pose, gripper open

    def hold(carry, states, rig, keys):
        return jnp.broadcast_to(still, (keys.shape[0], 2, 7)), carry

    policy = Controller(init=lambda b: None, act=hold, observes=False, actions_per_call=2, renders=False)
    steps = 40
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(2))
    out = jax.device_get(takeover.make_takeover_rollout(env, policy, expert, steps)(keys, np.array([0, 5]),
                                                                                     jax.random.PRNGKey(0)))
    final, ref = experts.make_expert_rollout(env, expert, steps, observe=False)(keys)
    # taken over at step 0 it is the expert's own episode, step for step
    np.testing.assert_array_equal(out["phase"][0], np.asarray(ref.phase[0]))
    np.testing.assert_allclose(out["action"][0], np.asarray(ref.action[0]), atol=1e-3)  # contact drift: 6e-5 by step 25
    # taken over at step 5: the policy's actions until then, the expert from its first phase after
    assert (out["phase"][1, :5] == -1).all() and out["phase"][1, 5] == 0
    np.testing.assert_allclose(out["action"][1, :5], np.broadcast_to(still, (5, 7)))
    assert np.abs(out["action"][1, 5:, :3]).max() > 0.005  # the expert moves the hand
    assert out["observation"].image.shape[:2] == (2, steps) and out["observation"].image.any()
    # resume: the reset scene starts at 'above'; a stamp the expert is lifting is carried on
    names = expert.phase_names
    lifting = int(np.asarray(ref.phase[0, -1]))
    assert names[lifting] in ("lift", "transfer"), names[lifting]
    held = jax.tree.map(lambda x: x[0], final)
    assert int(expert.resume_state(held).phase) == names.index("lift")
    assert int(expert.resume_state(env.reset(keys[0])).phase) == 0


@pytest.mark.slow  # two rollout compiles (one rendering every step), 7 min on 2 busy cores
def test_lift_fragile_expert_takes_over_a_held_box_without_letting_go():
    from mla_jax.evaluation.rollout import expert_controller

    env = env_lib.make_env(get_task("lift_fragile"))
    expert = experts.make_expert(env)
    names = expert.phase_names
    steps = env.task.episode_length
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(2))
    _, ref = experts.make_expert_rollout(env, expert, steps, observe=False)(keys)
    phases = np.asarray(ref.phase[0])
    lifting = int(np.argmax(phases == names.index("lift"))) + 3  # a few steps into the lift: the box is held up
    assert phases[lifting] == names.index("lift")
    grip_held = float(np.asarray(ref.action[0, lifting, 6]))
    # the expert itself drives env 0 up to the middle of its lift, then takes over as if from a
    # policy; env 1 is taken over at reset
    out = jax.device_get(takeover.make_takeover_rollout(env, expert_controller(env), expert, steps)(
        keys, np.array([lifting, 0]), jax.random.PRNGKey(0)))
    # resumed in the grip, not from 'above', and lifting on: no settle in mid-air
    assert out["phase"][0, lifting] == names.index("lift")
    after = out["action"][0, lifting:, 6]
    np.testing.assert_allclose(after, grip_held, atol=1e-6)  # the force rule is met: the same grip, never opened
    assert out["success"][0, -1] and out["success"][1, -1]
    assert out["phase"][1, 0] == 0


def test_shared_statistics_give_the_takeovers_the_checkpoints_normalization(tmp_path):
    from mla_jax.data.normalization import load_stats
    from mla_jax.training.checkpoints import CheckpointError, load_policy_checkpoint
    from test_serving import TASK_DATASET, _tiny_checkpoint

    ckpt = _tiny_checkpoint(tmp_path / "run")
    task = TASK_DATASET.removeprefix("mla_rig_")
    written = load_stats(takeover.write_shared_statistics(ckpt, task, tmp_path / "stats.json"))
    assert sorted(written) == sorted([TASK_DATASET, TASK_DATASET + "_takeover"])
    own = load_policy_checkpoint(ckpt).statistics[TASK_DATASET]
    for entry in written.values():
        np.testing.assert_array_equal(entry.action.low, own.action.low)
        np.testing.assert_array_equal(entry.action.high, own.action.high)
        np.testing.assert_array_equal(entry.state.low, own.state.low)
    with pytest.raises(CheckpointError, match="no entry 'mla_rig_wipe_board'"):
        takeover.write_shared_statistics(ckpt, "wipe_board", tmp_path / "other.json")
