"""Successes of press_stamp_hidden evaluations by each episode's hidden spring stiffness.

    python scripts/success_by_stiffness.py EVAL/report.json [...] [--bins 4]

The stiffness of every evaluated episode is drawn again from its reset key (the keys evaluate.py
used: ``rollout.evaluation_keys`` with the report's seed and batch), so nothing but the report is
read; the bins split the task's log-uniform range into equal parts.
"""
from __future__ import annotations

import argparse
import json

import jax
import numpy as np

from mla_jax.evaluation.rollout import evaluation_keys
from mla_jax.sim.tasks import _common
from mla_jax.sim.tasks import press_stamp

TASK = "press_stamp_hidden"


def episode_stiffness(seed: int, episodes: int, batch: int) -> np.ndarray:
    """N/m of the spring of each of the first ``episodes`` evaluation episodes -> f32[episodes]."""
    out = []
    for i in range(-(-episodes // batch)):
        keys, _ = evaluation_keys(seed, TASK, i, batch)
        for key in keys:
            k_init, _ = jax.random.split(key)  # as RigEnv.reset hands the task its key
            out.append(float(_common.log_uniform(jax.random.fold_in(k_init, press_stamp.HIDDEN_STREAM),
                                                 *press_stamp.HIDDEN_SPRING_STIFFNESS)))
    return np.asarray(out[:episodes], np.float32)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("reports", nargs="+")
    p.add_argument("--bins", type=int, default=4)
    args = p.parse_args(argv)
    edges = np.geomspace(*press_stamp.HIDDEN_SPRING_STIFFNESS, args.bins + 1)
    edges[-1] *= 1.0001  # the top draw falls in the last bin
    for path in args.reports:
        report = json.load(open(path))
        result, meta = report["tasks"][TASK], report["meta"]
        if not str(meta.get("reset_keys", "fresh")).startswith("fresh"):
            raise SystemExit(f"{path}: evaluated on demonstration keys; this reads fresh evaluation keys only")
        k = episode_stiffness(int(meta["seed"]), int(result["episodes"]), int(meta["batch"]))
        success = np.asarray(result["per_episode_success"], bool)
        cells = []
        for lo, hi in zip(edges[:-1], edges[1:]):
            inside = (k >= lo) & (k < hi)
            cells.append(f"{lo:.0f}-{min(hi, edges[-1] / 1.0001):.0f} N/m: {int(success[inside].sum())}/{int(inside.sum())}")
        print(f"{path}: {int(success.sum())}/{len(success)};  " + ";  ".join(cells))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
