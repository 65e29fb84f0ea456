"""The ablation table and chart from per-variant evaluation reports."""
import json
import math

import numpy as np
import pytest
from PIL import Image

from mla_jax.evaluation import ablations


def _report(root, variant, tasks):
    path = root / variant / "eval" / "report.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps({"tasks": {t: {"successes": k, "episodes": n, "mean_progress": p}
                                          for t, (k, n, p) in tasks.items()}}))


def _wilson(k, n, z=1.959963984540054):
    # worked from the formula, not from the module's helper
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return centre - half, centre + half


def test_table_compares_each_variant_with_the_full_model_and_names_missing_ones(tmp_path, capsys):
    _report(tmp_path, "full", {"press_stamp_hidden": (30, 50, 0.7), "wipe_board_hidden": (20, 50, 0.5)})
    _report(tmp_path, "no_tactile", {"press_stamp_hidden": (12, 50, 0.4), "wipe_board_hidden": (17, 50, 0.45)})
    assert ablations.main([str(tmp_path), "--variants", "full,no_tactile,no_point_cloud"]) == 0
    table = (tmp_path / "ablations.md").read_text()
    assert table == capsys.readouterr().out.split("wrote ")[0]
    lines = table.splitlines()
    lo, hi = _wilson(30, 50)
    assert lines[2] == f"| full | press_stamp_hidden | 30 / 50 | 0.60 | [{lo:.2f}, {hi:.2f}] | 0.70 |  |"
    lo, hi = _wilson(12, 50)
    # 60 % [0.46, 0.72] against 24 % [0.14, 0.37]: apart; 40 % against 34 %: overlapping
    assert lines[4] == (f"| no_tactile | press_stamp_hidden | 12 / 50 | 0.24 | [{lo:.2f}, {hi:.2f}] | 0.40 "
                        "| -36 points (intervals apart) |")
    assert lines[5].endswith("| -6 points (intervals overlap) |")
    assert lines[6] == "| no_point_cloud | (no report) | | | | | |"
    img = np.asarray(Image.open(tmp_path / "ablations.png"))
    assert img.shape == (360, 720, 3)
    # the full model's press_stamp bar (first colour) is drawn, up to 60 % of the plot's height
    blue = np.all(img == ablations._COLOURS[0], axis=-1)
    rows = np.nonzero(blue.any(axis=1))[0]
    plot_top, plot_h = 16, 360 - 16 - 72
    assert rows.min() - plot_top == pytest.approx(plot_h * 0.4, abs=2)


def test_a_broken_report_is_named(tmp_path):
    path = tmp_path / "full" / "eval" / "report.json"
    path.parent.mkdir(parents=True)
    path.write_text('{"tasks": {"press_stamp": {"successes": 3}}}')
    with pytest.raises(ValueError, match=r"full/eval/report.json: not an evaluation report \(KeyError"):
        ablations.read_rows(tmp_path, ["full"])
    (tmp_path / "empty").mkdir()
    assert ablations.main([str(tmp_path / "empty")]) == 1  # no report at all: a failure
    assert "| full | (no report) |" in (tmp_path / "empty" / "ablations.md").read_text()
