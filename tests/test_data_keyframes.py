"""Keyframe rules and keyframe actions, against hand-worked trajectories, PerAct's loop and the
rig's scripted experts (a recorded fixture; the rollouts themselves are in test_sim_keyframes)."""
import pathlib

import numpy as np
import pytest

from mla_jax.data.actions import keyframe_action_chunks, pose_delta, recorded_action_chunks, wrap_angle
from mla_jax.data.config import KeyframeConfig
from mla_jax.data.keyframes import discover_keyframes, merge_close_keyframes, next_keyframe_after, rig_events


def _peract_reference(gripper_open, joint_velocities, stopping_delta=0.1):
    """A line-by-line transcription of RLBench's ``keypoint_discovery`` (before its final merge)."""
    demo_len = len(gripper_open)

    def is_stopped(i, stopped_buffer):
        next_is_not_final = i == demo_len - 2
        gripper_state_no_change = i < demo_len - 2 and (
            gripper_open[i] == gripper_open[i + 1]
            and gripper_open[i] == gripper_open[i - 1]
            and gripper_open[i - 2] == gripper_open[i - 1]
        )
        small_delta = np.allclose(joint_velocities[i], 0, atol=stopping_delta)
        return stopped_buffer <= 0 and small_delta and (not next_is_not_final) and gripper_state_no_change

    keypoints = []
    prev = gripper_open[0]
    stopped_buffer = 0
    for i in range(demo_len):
        stopped = is_stopped(i, stopped_buffer)
        stopped_buffer = 4 if stopped else stopped_buffer - 1
        last = i == demo_len - 1
        if i != 0 and (gripper_open[i] != prev or last or stopped):
            keypoints.append(i)
        prev = gripper_open[i]
    return keypoints


def test_hand_worked_trajectory():
    # 12 frames: moving, stopped on 3..6, gripper closes at 8, last frame 11.
    t = 12
    qvel = np.full((t, 7), 0.5)
    qvel[3:7] = 0.0
    gripper = np.where(np.arange(t) < 8, 1.0, 0.0)
    # stop at 3 (buffer reset to 4, so 4..6 are not stops), close at 8, last at 11
    np.testing.assert_array_equal(discover_keyframes(gripper, qvel), [3, 8, 11])


def test_stop_buffer_allows_second_stop_after_four_frames():
    t = 14
    qvel = np.zeros((t, 7))
    qvel[:2] = 1.0
    gripper = np.ones(t)
    cfg = KeyframeConfig(min_gap=1)
    # stops at 2, then buffer 4 -> next allowed at 2 + 5 = 7, then 12 is second-to-last: not a stop
    np.testing.assert_array_equal(discover_keyframes(gripper, qvel, cfg), [2, 7, 13])


def test_stop_next_to_gripper_change_is_not_a_stop():
    t = 10
    qvel = np.full((t, 7), 0.5)
    qvel[4] = 0.0  # stopped, but the gripper changes at 5
    gripper = np.where(np.arange(t) < 5, 1.0, 0.0)
    np.testing.assert_array_equal(discover_keyframes(gripper, qvel), [5, 9])


def test_close_keyframes_merged_keep_later():
    np.testing.assert_array_equal(merge_close_keyframes(np.array([3, 4, 9, 10]), 2), [4, 10])
    np.testing.assert_array_equal(merge_close_keyframes(np.array([3, 5, 6, 20]), 4), [6, 20])
    # gripper toggled on consecutive frames, merged by min_gap
    gripper = np.array([1, 1, 1, 0, 1, 1, 1, 1], float)
    np.testing.assert_array_equal(discover_keyframes(gripper, None, KeyframeConfig(min_gap=2)), [4, 7])
    np.testing.assert_array_equal(discover_keyframes(gripper, None, KeyframeConfig(min_gap=1)), [3, 4, 7])


def test_dense_mode_and_degenerate_lengths():
    np.testing.assert_array_equal(discover_keyframes(np.ones(5), None, KeyframeConfig(mode="dense")), [1, 2, 3, 4])
    assert discover_keyframes(np.ones(1), None).size == 0
    np.testing.assert_array_equal(discover_keyframes(np.ones(2), None), [1])


def test_two_arms_either_gripper_change_counts():
    g = np.ones((9, 2))
    g[4:, 1] = 0.0  # second arm closes at 4
    np.testing.assert_array_equal(discover_keyframes(g, None), [4, 8])


@pytest.mark.parametrize("seed", range(6))
def test_matches_peract_loop_on_random_trajectories(seed):
    rng = np.random.default_rng(seed)
    t = int(rng.integers(20, 60))
    qvel = rng.normal(0, 0.5, (t, 7)) * (rng.random((t, 1)) > 0.35)  # frequent full stops
    qvel[:2] = 1.0  # moving at the start (PerAct's i - 2 wraps around there)
    gripper = (np.cumsum(rng.random(t) < 0.1) % 2 == 0).astype(float)
    ours = discover_keyframes(gripper, qvel, KeyframeConfig(min_gap=1))
    assert ours.tolist() == _peract_reference(gripper > 0.5, qvel)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="joint_vel"):
        discover_keyframes(np.ones(5), np.ones((4, 7)))
    with pytest.raises(ValueError, match="mode"):
        KeyframeConfig(mode="every")


def test_next_keyframe_after():
    np.testing.assert_array_equal(next_keyframe_after(np.array([2, 5]), 7), [2, 2, 5, 5, 5, -1, -1])


def test_keyframe_actions_hand_worked():
    # one arm; state rows: xyz, rpy, gripper
    state = np.zeros((6, 7), np.float32)
    state[:, 0] = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]
    state[:, 5] = [3.1, 3.12, -3.13, -3.1, 0.0, 0.0]  # yaw crosses +-pi between frames 1 and 2
    gripper = np.array([[1], [1], [1], [0], [0], [0]], np.float32)
    anchors = np.array([0, 3])
    acts, mask = keyframe_action_chunks(state, gripper, anchors, np.array([3, 5]), horizon=2, num_arms=1)
    assert acts.shape == (2, 2, 7)
    np.testing.assert_array_equal(mask, [[True, True], [True, False]])
    np.testing.assert_allclose(acts[0, 0, 0], 0.3, atol=1e-6)  # 0 -> 3
    np.testing.assert_allclose(acts[0, 0, 5], -3.1 - 3.1 + 2 * np.pi, atol=1e-5)  # wrapped, small
    assert acts[0, 0, 6] == 0.0  # gripper at keyframe 3
    np.testing.assert_allclose(acts[0, 1, 0], 0.2, atol=1e-6)  # 3 -> 5
    np.testing.assert_allclose(acts[1, 0], acts[0, 1])  # chunk continues from the keyframe
    np.testing.assert_allclose(acts[1, 1], acts[1, 0])  # padding repeats the last valid action


def test_pose_delta_two_arms_and_absolute_rotation():
    a = np.zeros(14, np.float32)
    b = np.arange(14, dtype=np.float32) / 10
    g = np.array([0.3, 0.7], np.float32)
    d = pose_delta(a, b, g, num_arms=2)
    np.testing.assert_allclose(d[[0, 1, 2, 7, 8, 9]], b[[0, 1, 2, 7, 8, 9]], atol=1e-6)
    np.testing.assert_allclose(d[[6, 13]], g)
    np.testing.assert_allclose(d[10:13], wrap_angle(b[10:13]), atol=1e-6)
    absolute = pose_delta(a + 5, b, g, num_arms=2, rotation="absolute")
    np.testing.assert_allclose(absolute[3:6], b[3:6])


def test_recorded_chunks_mask_the_episode_end():
    actions = np.arange(4 * 7, dtype=np.float32).reshape(4, 7)
    chunks, mask = recorded_action_chunks(actions, np.array([0, 2, 3]), horizon=3)
    np.testing.assert_array_equal(mask, [[1, 1, 1], [1, 1, 0], [1, 0, 0]])
    np.testing.assert_array_equal(chunks[1, :2], actions[2:4])
    np.testing.assert_array_equal(chunks[2, 2], actions[3])


# ------------------------------------------------------------------------------------------
# The 'rig' rule (state, gripper command, tactile)
RIG = KeyframeConfig(mode="rig")


def _rig_trajectory(t=24):
    """One arm: 3 cm steps into frames 1..5, a short step into 6 (a waypoint passed through),
    1.2 cm steps into 7..9, a 1 mm step into 10 then rest; gripper command 1 -> 0 at 13; the pads
    feel it from 14 (5 N); moving again into 17..22 with a one-frame shear spike at 19; last 23."""
    step = np.zeros((t, 3))
    step[1:6, 2] = -0.03
    step[6, 2] = -0.006  # above rest_speed: only the slow-down rule sees it
    step[7:10, 2] = -0.012
    step[10, 2] = -0.001
    step[17:23, 0] = 0.02
    xyz = np.cumsum(step, axis=0) + [0.5, 0.0, 0.4]
    rpy = np.tile([np.pi, 0.0, 0.3], (t, 1))
    gripper = np.where(np.arange(t) < 13, 1.0, 0.0)
    state = np.concatenate([xyz, rpy, np.where(np.arange(t) < 14, 1.0, 0.45)[:, None]], axis=1)
    tactile = np.zeros((t, 1, 12))
    tactile[14:, 0, [0, 6]] = 5.0
    tactile[19, 0, 1] = 4.0  # one-frame shear spike: debounced away
    return gripper, state, tactile


def test_rig_rule_hand_worked():
    gripper, state, tactile = _rig_trajectory()
    events = rig_events(gripper[:, None], state, tactile, RIG, split=True)
    # slow-down at 6, rest at 10 (not again while resting), rest at 23 (the hand stopped)
    assert np.flatnonzero(events["rest"]).tolist() == [6, 10, 23]
    assert np.flatnonzero(events["gripper"]).tolist() == [13]  # a one-frame jump: no 'ramp ended' event
    assert np.flatnonzero(events["contact"]).tolist() == [14]
    assert not events["shear"].any()
    # 13 and 14 are merged (min_gap 2 keeps the later); no keyframe while the hand moves at 17..22
    np.testing.assert_array_equal(discover_keyframes(gripper, None, RIG, state=state, tactile=tactile),
                                  [6, 10, 14, 23])
    # without the slow-down rule only full rests count
    no_slowdown = KeyframeConfig(mode="rig", slowdown=None)
    np.testing.assert_array_equal(discover_keyframes(gripper, None, no_slowdown, state=state, tactile=tactile),
                                  [10, 14, 23])


def test_rig_rule_reads_the_state_not_joint_velocities():
    gripper, state, tactile = _rig_trajectory()
    still = np.zeros((len(gripper), 7))  # the rig's servos: |qvel| ~ 0 at every observation
    ours = discover_keyframes(gripper, still, RIG, state=state, tactile=tactile)
    # a privileged state (object poses appended) gives the same keyframes
    privileged = np.concatenate([state, np.random.default_rng(0).normal(size=(len(state), 14))], axis=1)
    np.testing.assert_array_equal(discover_keyframes(gripper, still, RIG, state=privileged, tactile=tactile), ours)
    # PerAct's rule on the same episode degenerates to 'every stop_buffer + 1 frames'
    np.testing.assert_array_equal(discover_keyframes(gripper, still, KeyframeConfig(mode="peract", min_gap=1)),
                                  [5, 10, 13, 15, 20, 23])
    # missing inputs switch their events off
    np.testing.assert_array_equal(discover_keyframes(gripper, None, RIG), [13, 23])


def test_rig_gripper_ramp_marks_its_start_and_end():
    g = np.ones(16)
    g[5:10] = 0.6 - 0.05 * np.arange(5)  # a squeeze closing step by step over frames 5..9, then held
    g[10:] = g[9]
    events = rig_events(g[:, None], None, None, RIG, split=True)
    assert np.flatnonzero(events["gripper"]).tolist() == [5, 10]
    np.testing.assert_array_equal(discover_keyframes(g, None, RIG), [5, 10, 15])


def test_rig_contact_release_hysteresis_and_two_arms():
    t = 20
    tactile = np.zeros((t, 2, 12))
    force = np.array([0, 0, 2, 2, 2, 0.8, 0.9, 0.7, 0.2, 0.1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0])
    tactile[:, 1, 6] = force  # second arm's right pad
    events = rig_events(np.ones((t, 2)), None, tactile, RIG, split=True)
    # on at 2 (>= 1 N for two frames); 0.8 and 0.9 stay above the 0.5 N release; off at 8
    assert np.flatnonzero(events["contact"]).tolist() == [2, 8]
    with pytest.raises(ValueError, match="tactile"):
        rig_events(np.ones((t, 2)), None, tactile[:, :1], RIG)
    with pytest.raises(ValueError, match="state"):
        rig_events(np.ones((t, 2)), np.zeros((t, 7)), None, RIG)


def test_rig_is_the_rig_datasets_default_mode():
    from mla_jax.data.config import DataConfig, DatasetConfig
    from mla_jax.data.pipeline import resolve_keyframes

    cfg = DataConfig(datasets=(DatasetConfig("mla_rig_press_stamp", "/x"), DatasetConfig("bridge_dataset", "/y")))
    rig, bridge = (resolve_keyframes(cfg, d) for d in cfg.datasets)
    assert rig.mode == "rig" and bridge.mode == "peract"
    pinned = DataConfig(datasets=cfg.datasets, keyframes=KeyframeConfig(mode="peract"))
    assert resolve_keyframes(pinned, pinned.datasets[0]).mode == "peract"
    # a 'peract' rule keys the statistics cache as before the 'rig' fields existed
    assert bridge.cache_dict() == {"mode": "peract", "stopping_delta": 0.1, "stop_buffer": 4, "min_gap": 2,
                                   "gripper_threshold": 0.5}
    assert rig.cache_dict()["shear_force"] == 3.0 and "stopping_delta" not in rig.cache_dict()
    assert discover_keyframes(np.ones(5), None).tolist() == [4]  # mode None outside a pipeline: 'peract'


# Per task: one scripted-expert episode (reset key PRNGKey(1000), no rendering), recorded with
# mla_jax.sim.experts.expert_episodes: state, tactile, action, arm joint velocities and the phase.
EXPERT_EPISODES = pathlib.Path(__file__).parent / "data" / "expert_episodes.npz"
# (min precision, min recall) of the 'rig' keyframes against the expert's phase changes (+-2 frames).
# Misses by design: phases that end on a timer while the hand holds still (close -> lift), force
# rules below the tactile thresholds (wipe_board's press -> wipe), a hand that speeds up without
# slowing down first (wipe -> lift_off). Extra keyframes: contact onsets inside a phase.
RIG_MATCH = {"press_stamp": (0.85, 0.85), "lift_fragile": (0.8, 0.8), "wipe_board": (0.95, 0.65),
             "place_dish_rack": (0.6, 0.75), "bimanual_lift": (0.95, 0.95)}


@pytest.mark.parametrize("task", sorted(RIG_MATCH))
def test_rig_keyframes_match_the_experts_phase_changes(task):
    from mla_jax.data.keyframes import phase_match_report

    data = np.load(EXPERT_EPISODES)
    ep = {k: data[f"{task}/{k}"] for k in ("state", "tactile", "action", "joint_vel", "phase")}
    rig = phase_match_report([ep], RIG)
    peract = phase_match_report([ep], KeyframeConfig(mode="peract"))
    min_precision, min_recall = RIG_MATCH[task]
    assert rig["precision"] >= min_precision and rig["recall"] >= min_recall, rig
    assert 0.6 * rig["phase_changes"] <= rig["keyframes"] <= rig["phase_changes"] + 2, rig
    # PerAct's rule fires about every stop_buffer + 1 = 5 frames on the rig (more keyframes than
    # phases, and a lower precision)
    assert peract["keyframes"] >= 1.4 * peract["phase_changes"] and peract["precision"] < rig["precision"]
    assert np.median(np.diff(peract["episodes"][0][0])) <= 5


def test_match_events_one_to_one():
    from mla_jax.data.keyframes import event_frames, match_events

    np.testing.assert_array_equal(event_frames(np.array([0, 0, 1, 1, 2, 2, 2, 3])), [2, 4, 7])
    m = match_events(np.array([3, 4, 10]), np.array([2, 9, 20]), tolerance=2)
    assert (m["matched"], m["precision"], m["recall"]) == (2, 2 / 3, 2 / 3)  # 3 and 4 share the one event at 2
    assert match_events(np.array([], np.int64), np.array([], np.int64))["precision"] == 1.0
