"""Successes of hidden-physics evaluations by each episode's hidden spring stiffness.

    python scripts/success_by_stiffness.py EVAL/report.json [...] [--bins 4]

For every hidden-stiffness task in a report (press_stamp_hidden's stamp spring, wipe_board_hidden's
felt; and lift_fragile_hidden's crush strength, in newtons), the stiffness of each evaluated episode
is recovered from its reset key (the keys evaluate.py used: ``rollout.evaluation_keys`` with the
report's seed and batch) through ``RigEnv.initial_info``, the same draw ``RigEnv.reset`` makes, so
nothing but the report is read; the bins split the task's log-uniform range into equal parts.
"""
from __future__ import annotations

import argparse
import json

import jax
import numpy as np

from mla_jax.evaluation.rollout import evaluation_keys
from mla_jax.sim.env import make_env
from mla_jax.sim.tasks import get_task, lift_fragile, press_stamp, wipe_board

# task -> (its info key, the (low, high) range it draws from log-uniformly, the range's unit)
HIDDEN_STIFFNESS = {
    "press_stamp_hidden": ("spring_stiffness", press_stamp.HIDDEN_SPRING_STIFFNESS, "N/m"),
    "wipe_board_hidden": ("felt_stiffness", wipe_board.HIDDEN_FELT_STIFFNESS, "N/m"),
    "lift_fragile_hidden": ("crush_force", lift_fragile.HIDDEN_CRUSH_FORCE, "N"),
}


def episode_stiffness(task: str, seed: int, episodes: int, batch: int) -> np.ndarray:
    """N/m of the hidden spring of each of the first ``episodes`` evaluation episodes of ``task``
    -> f32[episodes]."""
    field = HIDDEN_STIFFNESS[task][0]
    env = make_env(get_task(task))
    initial_info = jax.jit(jax.vmap(env.initial_info))
    out = [np.asarray(initial_info(evaluation_keys(seed, task, i, batch)[0])[field])
           for i in range(-(-episodes // batch))]
    return np.concatenate(out)[:episodes].astype(np.float32)


def stiffness_bins(stiffness: np.ndarray, low: float, high: float, bins: int) -> tuple[np.ndarray, np.ndarray]:
    """Equal log-width bins over [low, high]: (edges f32[bins + 1], each episode's bin i32[N]);
    a draw at ``high`` itself falls in the last bin."""
    edges = np.geomspace(low, high, bins + 1)
    return edges, np.clip(np.digitize(stiffness, edges) - 1, 0, bins - 1)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("reports", nargs="+")
    p.add_argument("--bins", type=int, default=4)
    args = p.parse_args(argv)
    for path in args.reports:
        with open(path) as f:
            report = json.load(f)
        meta = report["meta"]
        if not str(meta.get("reset_keys", "fresh")).startswith("fresh"):
            raise SystemExit(f"{path}: evaluated on demonstration keys; this reads fresh evaluation keys only")
        tasks = [t for t in report["tasks"] if t in HIDDEN_STIFFNESS]
        if not tasks:
            raise SystemExit(f"{path}: no hidden-stiffness task ({', '.join(HIDDEN_STIFFNESS)}) in its report")
        for task in tasks:
            result = report["tasks"][task]
            k = episode_stiffness(task, int(meta["seed"]), int(result["episodes"]), int(meta["batch"]))
            success = np.asarray(result["per_episode_success"], bool)
            _, (low, high), unit = HIDDEN_STIFFNESS[task]
            edges, which = stiffness_bins(k, low, high, args.bins)
            digits = 0 if unit == "N/m" else 2
            cells = [f"{edges[b]:.{digits}f}-{edges[b + 1]:.{digits}f} {unit}: "
                     f"{int(success[which == b].sum())}/{int((which == b).sum())}" for b in range(args.bins)]
            print(f"{path} {task}: {int(success.sum())}/{len(success)};  " + ";  ".join(cells))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
