import imageio.v3 as iio
import numpy as np
import pytest

from mla_jax.evaluation.video import episode_video_frames, tactile_video_frames, write_video
from mla_jax.sim.control import MAX_DELTA_POS


def test_tactile_panel_traces_and_gif_round_trip(tmp_path):
    t, h, w = 6, 16, 16
    frames = np.zeros((t, h, w, 3), np.uint8)
    tactile = np.zeros((t, 1, 12), np.float32)
    tactile[3:, 0, 0] = 5.0  # left pad pressed from frame 3 on
    out = tactile_video_frames(frames, tactile)
    assert out.shape == (t, h, 2 * w, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(out[:, :, :w], frames)
    def red_rows(frame):
        red = (out[frame, :, w:, 0] > 200) & (out[frame, :, w:, 1] < 100)
        return np.nonzero(red.any(axis=1))[0]

    # before the press no red (left-pad normal force) pixel is raised; after it the trace reaches the top
    assert not (red_rows(2) < h - 3).any()
    assert red_rows(t - 1).min() <= 1
    path = write_video(tmp_path / "ep.gif", out)
    back = iio.imread(path)
    assert back.shape[0] == t and back.shape[1:3] == (h, 2 * w)


def test_tactile_video_rejects_mismatched_lengths():
    with pytest.raises(ValueError, match="tactile"):
        tactile_video_frames(np.zeros((3, 8, 8, 3), np.uint8), np.zeros((4, 1, 12)))


def test_a_diverged_episode_with_nan_tactile_still_renders():
    from mla_jax.evaluation.video import tactile_video_frames

    tactile = np.full((6, 1, 12), 2.0, np.float32)
    tactile[3:] = np.nan  # the simulation diverged after step 3
    out = tactile_video_frames(np.zeros((6, 16, 16, 3), np.uint8), tactile)
    assert out.shape == (6, 16, 32, 3)
    # the finite part is drawn at full scale (2 N is the panel's top), not blanked by the NaNs
    assert (out[2, :, 16:] != 255).any()


def test_action_panel_traces_the_executed_motion_and_gripper():
    t, h, w = 5, 20, 20
    actions = np.zeros((t, 7), np.float32)
    actions[:, 6] = 0.0  # gripper closed throughout
    actions[3:, 2] = MAX_DELTA_POS  # the hand moves up at full speed from step 3 on
    out = episode_video_frames(np.zeros((t, h, w, 3), np.uint8), np.zeros((t, 1, 12), np.float32), actions)
    assert out.shape == (t, h, 3 * w, 3)
    panel = out[:, :, 2 * w:]
    blue = lambda f: np.nonzero(((panel[f, :, :, 2] > 200) & (panel[f, :, :, 0] < 100)).any(axis=1))[0]
    dark = lambda f: np.nonzero((panel[f].max(axis=-1) < 60).any(axis=1))[0]
    assert blue(2).min() >= h // 2 - 2  # dz = 0: on the middle line
    assert blue(t - 1).min() <= 1  # dz = +5 cm: at the top
    assert dark(0).max() >= h - 3 and dark(0).min() >= h // 2  # gripper 0 (closed) at the bottom
    with pytest.raises(ValueError, match="actions"):
        episode_video_frames(np.zeros((t, h, w, 3), np.uint8), np.zeros((t, 1, 12)), np.zeros((t + 1, 7)))


def test_render_view_at_the_policy_size_is_the_observation_and_scales_up():
    import jax

    from mla_jax.evaluation.video import render_view
    from mla_jax.sim import probes
    from mla_jax.sim.env import make_env
    from mla_jax.sim.tasks import get_task

    env = make_env(get_task("press_stamp"))
    state = jax.jit(env.reset)(jax.random.PRNGKey(1))
    image = np.asarray(jax.jit(env.observe)(state).image)  # the policy's 64 x 64 camera
    qpos = np.asarray(state.data.qpos)[None]
    same = render_view(env, qpos, size=image.shape[0])[0]
    # the same rays, cast from positions alone (kinematics, not the stepped simulation)
    assert np.mean(same != image) < 1e-3
    big = render_view(env, np.repeat(qpos, 2, axis=0), size=4 * image.shape[0])
    assert big.shape == (2, 256, 256, 3) and big.dtype == np.uint8
    # 4 x 4 blocks of the 256 px view average to about the 64 px image
    pooled = big[0].reshape(64, 4, 64, 4, 3).astype(np.float32).mean(axis=(1, 3))
    assert np.mean(np.abs(pooled - image)) < 8.0
    with pytest.raises(ValueError, match="nq"):
        render_view(env, qpos[:, :3])
    # with each frame's task info the view is the episode's model: here a probe's unseen colours
    probe_env = make_env(probes.probe_task(get_task("press_stamp"), "colour"))
    probe_state = jax.jit(probe_env.reset)(jax.random.PRNGKey(1))
    recoloured = np.asarray(jax.jit(probe_env.observe)(probe_state).image)
    probe_qpos = np.asarray(probe_state.data.qpos)[None]
    info = jax.tree_util.tree_map(lambda x: np.asarray(x)[None], probe_state.info)
    assert np.mean(np.any(render_view(probe_env, probe_qpos, size=64)[0] != recoloured, -1)) > 10 / 64 ** 2
    assert np.mean(render_view(probe_env, probe_qpos, size=64, info=info)[0] != recoloured) < 1e-3
    with pytest.raises(ValueError, match=r"one entry per frame \(1\)"):
        render_view(probe_env, probe_qpos, info={"probe_rgb": np.zeros((2, 3))})
