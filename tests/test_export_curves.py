"""scripts/export_curves.py: a run's metrics log and evaluation reports as docs/curves' CSVs."""
import csv
import importlib.util
import json
import pathlib

import pytest

_SPEC = importlib.util.spec_from_file_location(
    "export_curves", pathlib.Path(__file__).resolve().parents[1] / "scripts" / "export_curves.py")
export_curves = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(export_curves)


def _report(path, successes, episodes, seed):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"meta": {"seed": seed}, "tasks": {"lift_fragile": {
        "successes": successes, "episodes": episodes, "success_rate": successes / episodes,
        "ci_low": 0.5, "ci_high": 0.9, "mean_progress": 0.75}}}))


def test_loss_and_success_csvs(tmp_path):
    run = tmp_path / "train"
    run.mkdir()
    lines = [{"step": 50, "loss": 0.3, "diffusion": 0.06, "contrastive": 2.4, "grad_norm": 4.3, "lr": 4.9e-4},
             {"step": 75, "eval": 1},  # not a training record: skipped
             {"step": 100, "loss": 0.1, "diffusion": 0.02, "grad_norm": 0.8, "lr": 9.9e-4}]  # no contrastive
    (run / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in lines) + "\n")
    _report(tmp_path / "a" / "report.json", 45, 50, 0)
    _report(tmp_path / "b" / "report.json", 83, 100, 1)
    out = tmp_path / "curves"
    assert export_curves.main(["--run", str(run), "--name", "x", "--out", str(out), "--eval",
                               f"3000:{tmp_path / 'a' / 'report.json'}", f"3000:{tmp_path / 'b' / 'report.json'}"]) == 0
    loss = list(csv.reader(open(out / "x_loss.csv")))
    assert loss == [["step", "loss", "diffusion_loss", "contrastive", "grad_norm", "lr"],
                    ["50", "0.3", "0.06", "2.4", "4.3", "0.00049"], ["100", "0.1", "0.02", "", "0.8", "0.00099"]]
    success = list(csv.reader(open(out / "x_success.csv")))
    assert success[1] == ["3000", "0", "45", "50", "0.900", "0.500", "0.900", "0.750"]
    assert success[2][:5] == ["3000", "1", "83", "100", "0.830"]
    assert not (out / "x_loss.png").exists()  # the run drew no curves.png


def test_bad_inputs_are_named(tmp_path):
    with pytest.raises(SystemExit, match="no metrics log"):
        export_curves.main(["--run", str(tmp_path), "--name", "x", "--out", str(tmp_path / "o")])
    (tmp_path / "metrics.jsonl").write_text('{"step": 1, "loss": 1}\nnot json\n')
    with pytest.raises(SystemExit, match="metrics.jsonl:2: not a JSON line"):
        export_curves.main(["--run", str(tmp_path), "--name", "x", "--out", str(tmp_path / "o")])
    (tmp_path / "metrics.jsonl").write_text('{"step": 1, "loss": 1}\n')
    with pytest.raises(SystemExit, match="expected STEP:REPORT"):
        export_curves.main(["--run", str(tmp_path), "--name", "x", "--out", str(tmp_path / "o"), "--eval", "r.json"])
