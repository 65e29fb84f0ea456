"""curves.png: metrics read back, the log axis worked by hand, and the drawn line where it belongs."""
import json

import numpy as np
import pytest
from PIL import Image

from mla_jax.training import curves


def _write(path, rows):
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_read_metrics_keeps_the_last_value_of_a_repeated_step(tmp_path):
    path = tmp_path / "metrics.jsonl"
    _write(path, [{"step": 10, "time": 1.0, "loss": 2.0}, {"step": 20, "time": 2.0, "loss": 1.0},
                  {"step": 20, "time": 3.0, "loss": 0.5, "diffusion": 0.25}])  # a resumed run re-logs 20
    m = curves.read_metrics(path)
    assert m["loss"][0].tolist() == [10, 20] and m["loss"][1].tolist() == [2.0, 0.5]
    assert m["diffusion"][0].tolist() == [20] and "time" not in m
    path.write_text('{"step": 1, "loss": 1}\nnot json\n')
    with pytest.raises(ValueError, match=r"metrics.jsonl:2: not a JSON line"):
        curves.read_metrics(path)


def test_log_axis_and_pixels_by_hand():
    assert curves.log_axis(np.array([0.003, 0.2])) == (1e-3, 1.0)
    assert curves.log_axis(np.array([5.0])) == (1.0, 10.0)
    size = (164, 140)  # plot area: x 64..163-24-1=139 (75 px wide), y 16..140-40-1=99
    x, y = curves.to_pixels([0, 50, 100], np.array([1e-3, 10 ** -1.5, 1.0]), (0, 100), (1e-3, 1.0), size)
    np.testing.assert_allclose(x, [64, 64 + 0.5 * 75, 64 + 75])
    np.testing.assert_allclose(y, [16 + 83, 16 + 0.5 * 83, 16])  # the decade's middle is the axis' middle


def test_a_falling_loss_is_drawn_from_top_left_to_bottom_right(tmp_path):
    steps = np.arange(50, 5001, 50)
    _write(tmp_path / "metrics.jsonl", [{"step": int(s), "loss": float(1.0 / s)} for s in steps])
    out = curves.write_training_curves(tmp_path)
    image = np.asarray(Image.open(out).convert("RGB")).astype(int)
    assert out == tmp_path / "curves.png" and image.shape == (420, 720, 3)
    blue = (np.abs(image - np.array(curves._COLOURS[0])).sum(-1) < 30)
    rows, cols = np.nonzero(blue[:, :600])  # the line, not the legend at the right
    left, right = rows[cols < 150], rows[cols > 450]
    assert left.size and right.size and left.mean() < right.mean() - 100
    with pytest.raises(ValueError, match="none of the metrics"):
        curves.plot_curves({"grad_norm": (np.array([1]), np.array([0.5]))}, keys=("loss",))
