"""Closed-loop success against training steps: evaluates each checkpoint of a run on the same
reset keys and writes one CSV row per checkpoint.

    python scripts/success_curve.py --checkpoints RUN/train/checkpoints --task press_stamp \\
        [--steps 2000,4000] [--episodes 50] [--batch 25] [--out CSV] [-- extra evaluate.py args]

Each checkpoint's report goes to ``<step>_eval/`` beside the CSV (default
``<checkpoints>/../success_curve.csv``); a checkpoint whose report already exists there is not
rerun, so the script can be called again as a run saves more checkpoints (give another ``--out``
for other evaluate.py arguments: the reports there are reused whatever they were run with).
"""
from __future__ import annotations

import argparse
import csv
import json
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoints", type=pathlib.Path, required=True,
                   help="a folder of step-numbered checkpoint folders (a run's train/checkpoints)")
    p.add_argument("--task", required=True)
    p.add_argument("--steps", default="", help="comma-separated steps (default: every checkpoint there)")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--batch", type=int, default=25)
    p.add_argument("--out", type=pathlib.Path, default=None)
    args, extra = p.parse_known_args(argv)
    extra = [a for a in extra if a != "--"]
    if not args.checkpoints.is_dir():
        p.error(f"--checkpoints {args.checkpoints} is not a folder")
    found = sorted(int(d.name) for d in args.checkpoints.iterdir() if d.is_dir() and d.name.isdigit())
    steps = [int(s) for s in args.steps.split(",") if s] or found
    missing = sorted(set(steps) - set(found))
    if missing:
        p.error(f"no checkpoint for step(s) {missing} in {args.checkpoints} (found {found})")
    out = args.out or args.checkpoints.parent / "success_curve.csv"
    rows = []
    for step in steps:
        report = out.parent / f"{step}_eval" / "report.json"
        if not report.exists():
            cmd = [sys.executable, str(ROOT / "evaluate.py"), "--checkpoint", str(args.checkpoints / str(step)),
                   "--tasks", args.task, "--episodes", str(args.episodes), "--batch", str(args.batch),
                   "--videos", "0", "--out", str(report.parent), *extra]
            print("+", " ".join(cmd), flush=True)
            subprocess.run(cmd, check=True)
        r = json.loads(report.read_text())["tasks"][args.task]
        rows.append({"step": step, "successes": r["successes"], "episodes": r["episodes"],
                     "success_rate": r["success_rate"], "ci_low": round(r["ci_low"], 3),
                     "ci_high": round(r["ci_high"], 3), "mean_progress": round(r["mean_progress"], 3)})
        print(json.dumps(rows[-1]), flush=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
