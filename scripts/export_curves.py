"""A run's curves as the small files ``docs/curves`` keeps: the loss curve of its metrics log as CSV
(and the training's own ``curves.png`` beside it), and the success rates of its evaluation reports.

    python scripts/export_curves.py --run RUN/train --name full_lift_fragile_scratch \\
        [--eval STEP:REPORT.json ...] [--out docs/curves]

writes ``NAME_loss.csv`` (step, loss, diffusion_loss, contrastive, grad_norm, lr: every logged
step), ``NAME_loss.png`` (a copy of ``RUN/curves.png`` where the run drew one) and, with
``--eval``, ``NAME_success.csv`` (one row per report: step, eval seed, successes, episodes, rate,
Wilson 95% bounds, mean progress; one task per report).
"""
from __future__ import annotations

import argparse
import csv
import json
import pathlib
import shutil
import sys

from mla_jax.training.curves import read_metrics

LOSS_COLUMNS = (("loss", "loss"), ("diffusion_loss", "diffusion"), ("contrastive", "contrastive"),
                ("grad_norm", "grad_norm"), ("lr", "lr"))


def loss_rows(metrics: pathlib.Path) -> list:
    """One row per logged training step (a resumed run's repeated steps keep their last value, as
    the run's own ``curves.png`` reads them)."""
    try:
        curves = read_metrics(metrics)
    except ValueError as e:
        raise SystemExit(str(e))
    by_step = {key: dict(zip(*curves[key])) for _, key in LOSS_COLUMNS if key in curves}
    steps = by_step.get("loss", {})  # records without a loss (evaluations, others) are not rows
    return [[int(step)] + [f"{by_step[key][step]:.6g}" if step in by_step.get(key, {}) else "" for _, key in LOSS_COLUMNS]
            for step in steps]


def success_row(step: str, report_path: pathlib.Path) -> list:
    report = json.loads(report_path.read_text())
    tasks = report.get("tasks", {})
    if len(tasks) != 1:
        raise SystemExit(f"{report_path}: expected one task, found {sorted(tasks)}")
    (result,) = tasks.values()
    return [step, report.get("meta", {}).get("seed", ""), result["successes"], result["episodes"],
            f"{result['success_rate']:.3f}", f"{result['ci_low']:.3f}", f"{result['ci_high']:.3f}",
            f"{result['mean_progress']:.3f}"]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", type=pathlib.Path, required=True, help="a training workdir (holds metrics.jsonl)")
    p.add_argument("--name", required=True, help="file name stem, e.g. full_lift_fragile_scratch")
    p.add_argument("--eval", nargs="*", default=[], metavar="STEP:REPORT", help="evaluation reports by step")
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("docs/curves"))
    args = p.parse_args(argv)
    metrics = args.run / "metrics.jsonl"
    if not metrics.is_file():
        raise SystemExit(f"{metrics}: no metrics log (is {args.run} a training workdir?)")
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / f"{args.name}_loss.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step"] + [name for name, _ in LOSS_COLUMNS])
        w.writerows(loss_rows(metrics))
    if (args.run / "curves.png").is_file():
        shutil.copyfile(args.run / "curves.png", args.out / f"{args.name}_loss.png")
    if args.eval:
        with open(args.out / f"{args.name}_success.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["step", "eval_seed", "successes", "episodes", "success_rate", "ci_low", "ci_high",
                        "mean_progress"])
            for item in args.eval:
                step, sep, path = item.partition(":")
                if not sep:
                    raise SystemExit(f"--eval {item!r}: expected STEP:REPORT.json")
                w.writerow(success_row(step, pathlib.Path(path)))
    print(f"wrote {args.out}/{args.name}_*")
    return 0


if __name__ == "__main__":
    sys.exit(main())
