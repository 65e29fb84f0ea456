"""Keyframe execution (``rollout.keyframe_controller``) on a stand-in rig whose pose follows the
clipped action exactly, so targets are reached in a known number of control steps.

The closed-loop checks on the MJX rig itself (a fixed target pose, and the lift_fragile expert's
own keyframes replayed) are ``slow``: tests/test_sim_keyframes.py.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mla_jax.evaluation import rollout


class PoseEnv:
    """Per arm a pose (xyz, rpy) moved by the action's deltas (the rig's clipping), z >= 0 (a
    table), and a gripper opening that moves half-way to the command each step (plus 0.5 at
    most: two steps from open to closed)."""

    episode_length = 30

    def __init__(self, num_arms=1, start=(0.4, 0.0, 0.3)):
        self.num_arms = num_arms
        self.start = jnp.asarray(start, jnp.float32)

    def reset(self, key):
        del key
        pose = jnp.concatenate([self.start, jnp.array([np.pi, 0.0, 0.0]), jnp.ones(1)])
        return {"pose": jnp.tile(pose, self.num_arms), "step": jnp.zeros((), jnp.int32)}

    def step(self, state, action):
        from mla_jax.sim import control

        out = []
        for i in range(self.num_arms):
            p, a = state["pose"][7 * i : 7 * i + 7], control.clip_action(action[7 * i : 7 * i + 7])
            xyz = p[:3] + a[:3]
            xyz = xyz.at[2].set(jnp.maximum(xyz[2], 0.0))
            rpy = rollout.wrap_angle(p[3:6] + a[3:6])
            g = p[6] + jnp.clip(a[6] - p[6], -0.5, 0.5)
            out.append(jnp.concatenate([xyz, rpy, g[None]]))
        return {"pose": jnp.concatenate(out), "step": state["step"] + 1}

    def success(self, state):
        return state["pose"][2] < 0.2

    def progress(self, state):
        return state["pose"][0]


def measure(states):
    return states["pose"]


def fixed_delta_policy(delta):
    """Returns the same keyframe action (pose delta + gripper) at every call; counts its calls."""
    delta = jnp.asarray(delta, jnp.float32)

    def act(carry, states, rig, key):
        del rig, key
        b = states["pose"].shape[0]
        return jnp.broadcast_to(delta, (b, delta.shape[0])), carry + 1

    return rollout.Controller(init=lambda b: jnp.zeros((b,), jnp.int32), act=act, observes=False)


def run_steps(env, controller, keys, num_steps):
    """Steps the controller, returning per step the action, the carry after it and the pose after it."""

    @jax.jit
    def run(keys):
        states = jax.vmap(env.reset)(keys)

        def body(c, i):
            states, carry = c
            actions, carry = controller.chunk(carry, states, None, jax.random.fold_in(jax.random.PRNGKey(0), i))
            states = jax.vmap(env.step)(states, actions[:, 0])
            return (states, carry), (actions[:, 0], carry, states["pose"])

        _, out = jax.lax.scan(body, (states, controller.init(keys.shape[0])), jnp.arange(num_steps))
        return out

    return jax.tree_util.tree_map(np.asarray, run(keys))


def test_fixed_target_reached_then_gripper_then_next_call():
    env = PoseEnv()
    # 12 cm along x, -5 cm along z (13 cm: 5 + 5 + 3 cm steps), yaw +0.5 rad (0.3 + 0.2), close the gripper
    delta = [0.12, 0.0, -0.05, 0.0, 0.0, 0.5, 0.0]
    ctl = rollout.keyframe_controller(fixed_delta_policy(delta), env, measure=measure)
    actions, carry, pose = run_steps(env, ctl, jax.random.split(jax.random.PRNGKey(0), 1), 8)
    start = np.array([0.4, 0.0, 0.3])
    np.testing.assert_allclose(np.linalg.norm(actions[:3, 0, :3], axis=-1), [0.05, 0.05, 0.03], atol=1e-6)
    np.testing.assert_allclose(pose[2, 0, :3], start + [0.12, 0.0, -0.05], atol=1e-6)  # reached after 3 steps
    np.testing.assert_allclose(pose[2, 0, 5], 0.5, atol=1e-6)
    # the gripper is held open while moving, commanded closed once the pose is reached (step 3)
    np.testing.assert_array_equal(actions[:, 0, 6], [1, 1, 1, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(pose[:6, 0, 6], [1, 1, 1, 0.5, 0.0, 0.0])
    # the opening stops moving at step 6: the next call (a new target 12 cm further) comes then
    calls = carry.calls[:, 0]
    np.testing.assert_array_equal(calls, [1, 1, 1, 1, 1, 1, 2, 2])
    np.testing.assert_array_equal(carry.policy[:, 0], calls)  # the policy ran exactly at those steps
    np.testing.assert_allclose(actions[6, 0, :3], [0.05 * 12 / 13, 0.0, -0.05 * 5 / 13], atol=1e-6)


def test_target_without_gripper_change_calls_again_once_reached():
    env = PoseEnv()
    ctl = rollout.keyframe_controller(fixed_delta_policy([0.0, 0.04, 0.0, 0.0, 0.0, 0.0, 1.0]), env, measure=measure)
    _, carry, _ = run_steps(env, ctl, jax.random.split(jax.random.PRNGKey(0), 1), 4)
    np.testing.assert_array_equal(carry.calls[:, 0], [1, 2, 3, 4])  # one step per 4 cm target


def test_unreachable_target_times_out():
    env = PoseEnv()
    ctl = rollout.keyframe_controller(fixed_delta_policy([0.0, 0.0, -0.5, 0.0, 0.0, 0.0, 1.0]), env, timeout=4,
                                      measure=measure)
    _, carry, pose = run_steps(env, ctl, jax.random.split(jax.random.PRNGKey(0), 1), 9)
    assert pose[-1, 0, 2] == 0.0  # on the table, target below it
    np.testing.assert_array_equal(carry.calls[:, 0], [1, 1, 1, 1, 2, 2, 2, 2, 3])


@pytest.mark.parametrize("num_arms", [1, 2])
def test_replayed_keyframes_asynchronous_environments_cond_equals_select(num_arms):
    env = PoseEnv(num_arms=num_arms)
    b, k = 3, 3
    rng = np.random.default_rng(0)
    start = np.tile(np.concatenate([[0.4, 0.0, 0.3], [np.pi, 0.0, 0.0], [1.0]]), num_arms)
    states = np.tile(start, (b, k, 1)).astype(np.float32)
    for i in range(b):  # keyframes at different distances per environment: targets end at different steps
        for j in range(k):
            states[i, j] = states[i, j - 1] if j else states[i, j]
            for a in range(num_arms):
                states[i, j, 7 * a : 7 * a + 3] += rng.uniform(-0.08, 0.08, 3) * (i + 1) + [0, 0, 0.1]
    grippers = np.ones((b, k, num_arms), np.float32)
    grippers[:, 1:] = 0.0  # close at the second keyframe
    outs = {}
    for strategy in ("cond", "select"):
        policy = rollout.keyframe_replay_controller(states, grippers, measure)
        ctl = rollout.keyframe_controller(policy, env, strategy=strategy, measure=measure)
        outs[strategy] = run_steps(env, ctl, jax.random.split(jax.random.PRNGKey(0), b), 24)
    jax.tree_util.tree_map(np.testing.assert_array_equal, outs["cond"], outs["select"])
    _, carry, pose = outs["cond"]
    # every environment ends on its last keyframe, gripper closed, after its own number of calls
    for i in range(b):
        for a in range(num_arms):
            np.testing.assert_allclose(pose[-1, i, 7 * a : 7 * a + 3], states[i, -1, 7 * a : 7 * a + 3], atol=1e-5)
            assert pose[-1, i, 7 * a + 6] == 0.0
    first_calls = [int(np.argmax(carry.calls[:, i] >= 2)) for i in range(b)]
    assert len(set(first_calls)) > 1, first_calls  # targets ended at different steps
    np.testing.assert_array_equal(carry.policy, carry.calls)  # each environment's replay index = its calls


def test_keyframe_controller_in_the_harnesses():
    env = PoseEnv()
    delta = [0.0, 0.0, -0.06, 0.0, 0.0, 0.0, 1.0]  # down 6 cm per target
    ctl = rollout.keyframe_controller(fixed_delta_policy(delta), env, measure=measure)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    fused = rollout.make_fused_evaluation(env, ctl, 10)(keys, jax.random.PRNGKey(1))
    loop = rollout.make_python_loop(env, ctl, 10)(keys, jax.random.PRNGKey(1))
    # z: 0.30 -> 0.25 -> 0.24 (target 1 reached, target 2 at 0.18) -> 0.19 < 0.2 after step 3
    np.testing.assert_array_equal(np.asarray(fused.length), [3, 3])
    np.testing.assert_array_equal(loop.length, [3, 3])
    np.testing.assert_allclose(np.asarray(fused.progress), loop.progress)


def test_bad_arguments():
    env = PoseEnv()
    with pytest.raises(ValueError, match="strategy"):
        rollout.keyframe_controller(fixed_delta_policy([0.0] * 7), env, strategy="every", measure=measure)
    with pytest.raises(ValueError, match="rotation"):
        rollout.keyframe_controller(fixed_delta_policy([0.0] * 7), env, rotation="quat", measure=measure)


def test_execution_follows_the_checkpoints_action_source():
    from mla_jax.training.checkpoints import resolve_action_source

    # '' keeps each dataset's registry default: the rig's datasets train on keyframe actions
    assert resolve_action_source({"data": {"action_source": ""}}, ["mla_rig_press_stamp"]) == "keyframe"
    assert resolve_action_source({"data": {"action_source": "recorded"}}, ["mla_rig_press_stamp"]) == "recorded"
    assert resolve_action_source({}, ["mla_rig_press_stamp", "bridge_dataset"]) == "mixed"
    assert resolve_action_source({}, []) == "" and resolve_action_source({}, ["not_a_dataset"]) == ""
    assert rollout.resolve_execution(None, "keyframe") == "keyframes"
    for source in ("recorded", "mixed", ""):
        assert rollout.resolve_execution(None, source) == "chunks"
    assert rollout.resolve_execution("chunks", "keyframe") == "chunks"
    with pytest.raises(ValueError, match="execution"):
        rollout.resolve_execution("waypoints", "keyframe")


def test_evaluate_cli_execution_flags():
    import evaluate

    args = evaluate.parse_args(["--checkpoint", "w", "--tasks", "lift_fragile", "--execution", "keyframes",
                                "--keyframe-timeout", "9"])
    assert args.execution == "keyframes" and args.keyframe_timeout == 9 and args.keyframe_strategy == "cond"
    assert evaluate.parse_args(["--checkpoint", "w", "--tasks", "lift_fragile"]).execution is None
    with pytest.raises(SystemExit):
        evaluate.parse_args(["--expert", "--tasks", "lift_fragile", "--execution", "keyframes"])
