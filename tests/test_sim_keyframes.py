"""Keyframes on the MJX rig itself (slow: each test compiles whole-episode rollouts).

* The 'rig' keyframe rule against the scripted experts' phase changes on fresh expert rollouts
  (press_stamp, lift_fragile), and the recorded fixture of tests/test_data_keyframes.py
  reproduced by the current experts.
* Keyframe execution (``rollout.keyframe_controller``) servoing to a fixed target pose, and
  completing lift_fragile from the expert's own keyframes (the fixture's episode replayed from
  the same reset key).
"""
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mla_jax.data.config import KeyframeConfig
from mla_jax.data.keyframes import discover_keyframes, phase_match_report
from mla_jax.evaluation import rollout
from mla_jax.sim import experts
from mla_jax.sim.env import make_env
from mla_jax.sim.tasks import get_task

FIXTURE = pathlib.Path(__file__).parent / "data" / "expert_episodes.npz"
FIXTURE_SEED = 1000  # the fixture's episodes were recorded from PRNGKey(1000)


@pytest.mark.slow
@pytest.mark.parametrize("task", ["press_stamp", "lift_fragile"])
def test_rig_keyframes_match_fresh_expert_rollouts(task):
    env = make_env(get_task(task))
    expert = experts.make_expert(env)
    run = experts.make_expert_rollout(env, expert, env.episode_length, observe=True, render=False)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(FIXTURE_SEED, FIXTURE_SEED + 4))
    _, traj = run(keys)
    episodes = experts.expert_episodes(traj, expert.done_phase)
    assert len(episodes) == 4, "the expert failed an episode"
    # the fixture is what the current expert does from the same key
    fixture = np.load(FIXTURE)
    for k in ("state", "tactile", "action", "joint_vel", "phase"):
        np.testing.assert_allclose(episodes[0][k], fixture[f"{task}/{k}"], atol=1e-4, err_msg=k)
    rig = phase_match_report(episodes, KeyframeConfig(mode="rig"))
    peract = phase_match_report(episodes, KeyframeConfig(mode="peract"))
    print(task, {k: v for k, v in rig.items() if k != "episodes"}, {k: v for k, v in peract.items() if k != "episodes"})
    assert rig["precision"] >= 0.75 and rig["recall"] >= 0.75, rig
    assert peract["keyframes"] >= 1.4 * peract["phase_changes"]  # PerAct's rule: every ~5 frames on the rig


@pytest.mark.slow
def test_keyframe_execution_reaches_a_fixed_pose_and_completes_lift_fragile():
    task = "lift_fragile"
    env = make_env(get_task(task))
    fixture = np.load(FIXTURE)
    state, action, tactile = (fixture[f"{task}/{k}"] for k in ("state", "action", "tactile"))
    gripper = action[:, 6:7]
    kf = discover_keyframes(gripper, None, KeyframeConfig(mode="rig"), state=state, tactile=tactile)
    # environment 0 replays the expert's keyframes; environment 1 gets one fixed target (every entry
    # the same): 10 cm along x, 5 cm along y, 15 cm down (18.7 cm: four 5 cm steps), yaw +0.4 rad
    fixed = state[0].copy()
    fixed[:3] += [0.10, 0.05, -0.15]
    fixed[5] += 0.4
    targets = np.stack([state[kf], np.tile(fixed, (len(kf), 1))]).astype(np.float32)
    grippers = np.stack([gripper[kf], np.ones((len(kf), 1))]).astype(np.float32)
    measure = rollout.rig_measure(env)
    ctl = rollout.keyframe_controller(rollout.keyframe_replay_controller(targets, grippers, measure), env)

    @jax.jit
    def run(keys):
        def body(c, _):
            states, carry = c
            actions, carry = ctl.chunk(carry, states, None, jax.random.PRNGKey(0))
            nxt = jax.vmap(env.step)(states, actions[:, 0])
            return (nxt, carry), (measure(nxt), carry.calls, jax.vmap(env.success)(nxt), nxt.info["broken"])

        states = jax.vmap(env.reset)(keys)
        return jax.lax.scan(body, (states, ctl.init(keys.shape[0])), None, length=env.episode_length)[1]

    pose, calls, success, broken = jax.tree_util.tree_map(
        np.asarray, run(jnp.stack([jax.random.PRNGKey(FIXTURE_SEED)] * 2)))
    # the fixed target: within 5 mm and 0.05 rad after 4 steps, and the next call comes at once
    err = np.linalg.norm(pose[:, 1, :3] - fixed[:3], axis=-1)
    rot = np.abs((pose[:, 1, 3:6] - fixed[3:6] + np.pi) % (2 * np.pi) - np.pi).max(-1)
    reached = int(np.argmax((err < 0.005) & (rot < 0.05)))
    assert reached == 3, (err[:6], rot[:6])  # pose after step index 3 = after 4 steps
    assert calls[reached, 1] == 1 and calls[reached + 1, 1] == 2
    assert err[reached:].max() < 0.005  # held there (the replay keeps returning the same target)
    # the expert's 5 keyframes complete the task, without breaking the box, in far fewer steps
    first = int(np.argmax(success[:, 0])) + 1
    print("lift_fragile from the expert's keyframes:", kf.tolist(), "success after", first, "steps; expert",
          len(state), "steps; policy calls until then", int(calls[first - 1, 0]))
    assert success[-1, 0] and not broken[:, 0].any()
    assert first < len(state) and calls[first - 1, 0] <= len(kf) + 1
