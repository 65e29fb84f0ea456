"""Success-rate statistics and the evaluation report (JSON + a printed table)."""
from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib
from typing import Sequence

import numpy as np

Z_95 = 1.959963984540054


def wilson_interval(successes: int, trials: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (95% by default).

    Unlike the normal approximation it stays inside [0, 1] and is sensible at 0 or n
    successes, which is common for small evaluation budgets.
    """
    if trials <= 0:
        raise ValueError(f"wilson_interval needs trials > 0, got trials={trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must be in [0, trials={trials}], got {successes}")
    p = successes / trials
    z2 = z * z
    denom = 1.0 + z2 / trials
    center = (p + z2 / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z2 / (4 * trials * trials)) / denom
    # the bounds are exactly 0 at no successes and 1 at all; say so rather than trust rounding
    low = 0.0 if successes == 0 else max(0.0, center - half)
    high = 1.0 if successes == trials else min(1.0, center + half)
    return low, high


@dataclasses.dataclass
class TaskResult:
    task: str
    episodes: int
    successes: int
    success_rate: float
    ci_low: float
    ci_high: float
    mean_progress: float
    mean_length: float
    per_episode_success: list[bool]
    per_episode_progress: list[float]
    per_episode_length: list[int]


def summarize_task(
    task: str, success: Sequence[bool], progress: Sequence[float], length: Sequence[int]
) -> TaskResult:
    """Aggregates per-episode outcomes of one task into a TaskResult."""
    success = np.asarray(success, bool)
    progress = np.asarray(progress, np.float64)
    length = np.asarray(length, np.int64)
    if not (success.shape == progress.shape == length.shape) or success.ndim != 1:
        raise ValueError(
            f"per-episode arrays of task {task!r} disagree: success {success.shape}, "
            f"progress {progress.shape}, length {length.shape}"
        )
    n = int(success.size)
    k = int(success.sum())
    low, high = wilson_interval(k, n)
    return TaskResult(
        task=task,
        episodes=n,
        successes=k,
        success_rate=k / n,
        ci_low=low,
        ci_high=high,
        mean_progress=float(progress.mean()),
        mean_length=float(length.mean()),
        per_episode_success=success.tolist(),
        per_episode_progress=progress.tolist(),
        per_episode_length=length.tolist(),
    )


def format_table(results: Sequence[TaskResult]) -> str:
    header = f"{'task':<18} {'episodes':>8} {'success':>8} {'95% CI':>15} {'progress':>9} {'length':>7}"
    lines = [header, "-" * len(header)]
    for r in results:
        ci = f"[{r.ci_low:.2f}, {r.ci_high:.2f}]"
        lines.append(
            f"{r.task:<18} {r.episodes:>8d} {r.success_rate:>8.2f} {ci:>15} "
            f"{r.mean_progress:>9.2f} {r.mean_length:>7.1f}"
        )
    return "\n".join(lines)


def write_report(path: str | pathlib.Path, results: Sequence[TaskResult], meta: dict) -> pathlib.Path:
    """Writes {'meta': ..., 'tasks': {name: TaskResult}} as JSON and returns the path."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"meta": meta, "tasks": {r.task: dataclasses.asdict(r) for r in results}}
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2))
    tmp.replace(path)
    return path


def write_html_report(path: str | pathlib.Path, results: Sequence[TaskResult], meta: dict,
                      videos: dict[str, Sequence[str | pathlib.Path]] | None = None) -> pathlib.Path:
    """Writes one self-contained HTML page beside report.json: the success table with Wilson 95%
    intervals, each episode's outcome (a cell per episode: success, progress and length on hover),
    the evaluation's settings and speed, and the recorded videos (``videos``: task -> GIF paths,
    linked relative to the page). Returns the path."""
    import html

    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    esc = lambda x: html.escape(str(x))
    rows = "".join(
        f"<tr><td>{esc(r.task)}</td><td>{r.episodes}</td><td>{r.successes}</td><td>{r.success_rate:.2f}</td>"
        f"<td>[{r.ci_low:.2f}, {r.ci_high:.2f}]</td><td>{r.mean_progress:.2f}</td><td>{r.mean_length:.1f}</td></tr>"
        for r in results)
    sections = []
    for r in results:
        cells = "".join(
            f'<span class="ep {"ok" if s else "fail"}" title="episode {i}: '
            f'{"success" if s else "failure"}, progress {p:.2f}, {n} steps">{i}</span>'
            for i, (s, p, n) in enumerate(zip(r.per_episode_success, r.per_episode_progress, r.per_episode_length)))
        clips = "".join(
            f'<figure><img src="{esc(pathlib.Path(os.path.relpath(v, path.parent)).as_posix())}" '
            f'alt="{esc(r.task)} episode video"><figcaption>{esc(pathlib.Path(v).stem)}</figcaption></figure>'
            for v in (videos or {}).get(r.task, []))
        sections.append(f"<h2>{esc(r.task)}</h2><div class=\"eps\">{cells}</div>"
                        + (f"<div class=\"videos\">{clips}</div>" if clips else ""))
    settings = esc(json.dumps(meta, indent=2, default=str))
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>MLA-JAX evaluation: {esc(meta.get("checkpoint", ""))}</title>
<style>
body {{ font-family: sans-serif; margin: 2em; }}
table {{ border-collapse: collapse; }} td, th {{ border: 1px solid #ccc; padding: 4px 10px; text-align: right; }}
td:first-child, th:first-child {{ text-align: left; }}
.eps {{ display: flex; flex-wrap: wrap; gap: 2px; max-width: 60em; }}
.ep {{ width: 2.2em; text-align: center; font-size: 0.75em; color: white; padding: 2px 0; }}
.ok {{ background: #2e8b57; }} .fail {{ background: #c0392b; }}
.videos {{ display: flex; flex-wrap: wrap; gap: 1em; }} img {{ max-width: 100%; }}
pre {{ background: #f6f6f6; padding: 1em; }}
</style></head><body>
<h1>Evaluation of {esc(meta.get("checkpoint", ""))}</h1>
<table><tr><th>task</th><th>episodes</th><th>successes</th><th>success</th><th>Wilson 95%</th>
<th>mean progress</th><th>mean length</th></tr>{rows}</table>
{"".join(sections)}
<h2>Settings</h2><pre>{settings}</pre>
</body></html>
"""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(page)
    tmp.replace(path)
    return path
