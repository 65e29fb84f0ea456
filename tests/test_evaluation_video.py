import imageio.v3 as iio
import numpy as np
import pytest

from mla_jax.evaluation.video import tactile_video_frames, write_video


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
