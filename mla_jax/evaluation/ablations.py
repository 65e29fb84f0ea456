"""The ablation table and chart: one row per (variant, task) from each variant's evaluation report.

    python -m mla_jax.evaluation.ablations OUT [--variants full,no_tactile,...] [--baseline full]

reads ``OUT/<variant>/eval/report.json`` (what ``scripts/ablations.sh`` writes for every variant)
and writes ``OUT/ablations.md`` (a Markdown table: successes, rate, Wilson 95% interval, mean
progress, and the difference to the baseline variant with whether the two intervals overlap)
and ``OUT/ablations.png`` (a bar per variant and task with its interval as a whisker), drawn with
Pillow as the training curves are. A variant without a report is listed as missing, not skipped
silently.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
from typing import Optional, Sequence

import numpy as np

from mla_jax.evaluation.report import wilson_interval

# scripts/ablations.sh's variants, in the paper's order (full model first)
VARIANTS = ("full", "no_tactile", "no_point_cloud", "image_only", "scene_contrastive", "no_contrastive",
            "sft_only", "adjacent_future")
_COLOURS = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75))


@dataclasses.dataclass(frozen=True)
class AblationRow:
    variant: str
    task: str
    successes: int
    episodes: int
    mean_progress: float

    @property
    def rate(self) -> float:
        return self.successes / self.episodes

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.episodes)


def read_rows(out_dir, variants: Sequence[str] = VARIANTS) -> tuple[list[AblationRow], list[str]]:
    """The rows of every variant's ``eval/report.json`` under ``out_dir``, and the variants that
    have none. A report that is not JSON or lacks a field raises ``ValueError`` naming the file."""
    rows, missing = [], []
    for variant in variants:
        path = pathlib.Path(out_dir) / variant / "eval" / "report.json"
        if not path.exists():
            missing.append(variant)
            continue
        try:
            tasks = json.loads(path.read_text())["tasks"]
            for task, r in tasks.items():
                rows.append(AblationRow(variant, task, int(r["successes"]), int(r["episodes"]),
                                        float(r["mean_progress"])))
        except (json.JSONDecodeError, KeyError, TypeError) as err:
            raise ValueError(f"{path}: not an evaluation report ({type(err).__name__}: {err})") from None
    return rows, missing


def markdown_table(rows: Sequence[AblationRow], baseline: str = "full", missing: Sequence[str] = ()) -> str:
    """One line per row; ``vs <baseline>``: the rate's difference in points and whether the two
    Wilson intervals are apart (the issue's bar for a claimed difference)."""
    base = {r.task: r for r in rows if r.variant == baseline}
    lines = [f"| variant | task | success | rate | Wilson 95% | mean progress | vs {baseline} |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lo, hi = r.interval
        if r.variant == baseline or r.task not in base:
            diff = ""
        else:
            b = base[r.task]
            blo, bhi = b.interval
            apart = hi < blo or lo > bhi
            diff = f"{100 * (r.rate - b.rate):+.0f} points ({'intervals apart' if apart else 'intervals overlap'})"
        lines.append(f"| {r.variant} | {r.task} | {r.successes} / {r.episodes} | {r.rate:.2f} | [{lo:.2f}, {hi:.2f}] "
                     f"| {r.mean_progress:.2f} | {diff} |")
    for variant in missing:
        lines.append(f"| {variant} | (no report) | | | | | |")
    return "\n".join(lines) + "\n"


def bar_chart(rows: Sequence[AblationRow], path, *, width: int = 720, height: int = 360) -> pathlib.Path:
    """Success rate per variant (groups) and task (colours) with Wilson 95% whiskers, as a PNG."""
    from PIL import Image, ImageDraw

    if not rows:
        raise ValueError("bar_chart: no rows to draw")
    variants = list(dict.fromkeys(r.variant for r in rows))
    tasks = list(dict.fromkeys(r.task for r in rows))
    left, top, right, bottom = 48, 16, 16, 72
    img = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(img)
    plot_w, plot_h = width - left - right, height - top - bottom
    y = lambda v: top + plot_h * (1.0 - v)
    for tick in np.linspace(0.0, 1.0, 6):
        draw.line([(left, y(tick)), (width - right, y(tick))], fill=(225, 225, 225))
        draw.text((4, y(tick) - 6), f"{tick:.1f}", fill=(0, 0, 0))
    group = plot_w / len(variants)
    longest = max(len(v) for v in variants)
    bar = group * 0.8 / len(tasks)
    by_key = {(r.variant, r.task): r for r in rows}
    for i, variant in enumerate(variants):
        x0 = left + i * group + group * 0.1
        for j, task in enumerate(tasks):
            r = by_key.get((variant, task))
            if r is None:
                continue
            colour = _COLOURS[j % len(_COLOURS)]
            bx = x0 + j * bar
            draw.rectangle([bx, y(r.rate), bx + bar * 0.9, y(0.0)], fill=colour)
            lo, hi = r.interval
            cx = bx + bar * 0.45
            draw.line([(cx, y(lo)), (cx, y(hi))], fill=(0, 0, 0), width=2)
            for v in (lo, hi):
                draw.line([(cx - bar * 0.2, y(v)), (cx + bar * 0.2, y(v))], fill=(0, 0, 0), width=2)
        # full names; every other one a line lower where they would run into each other
        label_y = height - bottom + 6 + (14 if i % 2 and group < 6.5 * longest else 0)
        draw.text((left + i * group + 2, label_y), variant, fill=(0, 0, 0))
    draw.line([(left, y(0.0)), (width - right, y(0.0))], fill=(0, 0, 0))
    for j, task in enumerate(tasks):  # legend
        lx = left + j * 170
        draw.rectangle([lx, height - 24, lx + 12, height - 12], fill=_COLOURS[j % len(_COLOURS)])
        draw.text((lx + 16, height - 25), task, fill=(0, 0, 0))
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)
    return path


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=pathlib.Path, help="scripts/ablations.sh's OUT (one folder per variant)")
    p.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated, in table order")
    p.add_argument("--baseline", default="full", help="the variant the others are compared with")
    args = p.parse_args(argv)
    rows, missing = read_rows(args.out, [v for v in args.variants.split(",") if v])
    table = markdown_table(rows, args.baseline, missing)
    (args.out / "ablations.md").write_text(table)
    print(table, end="")
    if rows:
        print(f"wrote {args.out / 'ablations.md'} and {bar_chart(rows, args.out / 'ablations.png')}")
    return 0 if rows else 1


if __name__ == "__main__":
    raise SystemExit(main())
