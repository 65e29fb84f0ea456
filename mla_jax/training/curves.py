"""Training curves as a PNG: ``curves.png`` beside ``metrics.jsonl`` when a run ends.

Drawn with Pillow (no plotting library): one panel, steps on x, a log-scale y (losses span
decades), one coloured line per metric, a legend with each metric's last value. ``python -m
mla_jax.training.curves WORKDIR`` redraws it for any run, finished or not.
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

DEFAULT_KEYS = ("loss", "diffusion", "contrastive", "future/image", "future/point_cloud", "future/tactile")
_COLOURS = ((31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14), (23, 190, 207))
_MARGIN = (64, 16, 24, 40)  # left, top, right, bottom (pixels)


def read_metrics(path) -> Dict[str, Tuple[np.ndarray, np.ndarray]]:
    """``metrics.jsonl`` -> ``{key: (steps i64[n], values f64[n])}`` for every numeric key but
    ``step`` and ``time``; a resumed run's repeated steps keep their last value. A line that is
    not JSON raises ``ValueError`` naming the file and the line."""
    rows: Dict[int, dict] = {}
    path = pathlib.Path(path)
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}:{number}: not a JSON line ({err.msg})") from None
        rows[int(row["step"])] = row
    out: Dict[str, Tuple[list, list]] = {}
    for step in sorted(rows):
        for key, value in rows[step].items():
            if key not in ("step", "time") and isinstance(value, (int, float)) and math.isfinite(value):
                out.setdefault(key, ([], []))
                out[key][0].append(step)
                out[key][1].append(float(value))
    return {k: (np.asarray(s, np.int64), np.asarray(v, np.float64)) for k, (s, v) in out.items()}


def log_axis(values: np.ndarray) -> Tuple[float, float]:
    """The (low, high) decades (powers of ten) that hold every positive value."""
    positive = values[values > 0]
    if positive.size == 0:
        return 1e-3, 1.0
    low, high = math.floor(math.log10(positive.min())), math.ceil(math.log10(positive.max()))
    return 10.0 ** low, 10.0 ** max(high, low + 1)


def to_pixels(steps, values, step_range, value_range, size) -> Tuple[np.ndarray, np.ndarray]:
    """Data -> pixel coordinates of the plot area: x linear in steps, y logarithmic, row 0 on top."""
    width, height = size
    left, top, right, bottom = _MARGIN
    s0, s1 = step_range
    v0, v1 = value_range
    fx = (np.asarray(steps, np.float64) - s0) / max(s1 - s0, 1)
    fy = (np.log10(np.maximum(values, v0)) - math.log10(v0)) / (math.log10(v1) - math.log10(v0))
    x = left + fx * (width - left - right - 1)
    y = top + (1.0 - fy) * (height - top - bottom - 1)
    return x, y


def plot_curves(metrics: Dict[str, Tuple[np.ndarray, np.ndarray]], keys: Sequence[str] = DEFAULT_KEYS,
                size: Tuple[int, int] = (720, 420), title: str = "") -> np.ndarray:
    """The curves of ``keys`` (those present) as uint8[height, width, 3]."""
    from PIL import Image, ImageDraw

    keys = [k for k in keys if k in metrics and metrics[k][0].size]
    if not keys:
        raise ValueError(f"none of the metrics {list(keys) or list(DEFAULT_KEYS)} was logged")
    width, height = size
    img = Image.new("RGB", size, (255, 255, 255))
    draw = ImageDraw.Draw(img)
    steps = np.concatenate([metrics[k][0] for k in keys])
    values = np.concatenate([metrics[k][1] for k in keys])
    step_range = (int(steps.min()), int(steps.max()))
    value_range = log_axis(values)
    left, top, right, bottom = _MARGIN
    draw.rectangle([left, top, width - right - 1, height - bottom - 1], outline=(0, 0, 0))
    decade = value_range[0]
    while decade <= value_range[1] * 1.0001:  # a grid line and a label per decade
        _, (y,) = to_pixels([step_range[0]], np.asarray([decade]), step_range, value_range, size)
        draw.line([left, y, width - right - 1, y], fill=(225, 225, 225))
        draw.text((4, y - 6), f"{decade:.0e}", fill=(0, 0, 0))
        decade *= 10.0
    for frac in (0.0, 0.5, 1.0):
        step = step_range[0] + frac * (step_range[1] - step_range[0])
        (x,), _ = to_pixels([step], np.asarray([value_range[1]]), step_range, value_range, size)
        draw.text((x - 12, height - bottom + 6), f"{int(round(step))}", fill=(0, 0, 0))
    draw.text((width // 2 - 12, height - 16), "step", fill=(0, 0, 0))
    for i, key in enumerate(keys):
        colour = _COLOURS[i % len(_COLOURS)]
        x, y = to_pixels(*metrics[key], step_range, value_range, size)
        if x.size == 1:
            draw.ellipse([x[0] - 2, y[0] - 2, x[0] + 2, y[0] + 2], fill=colour)
        else:
            draw.line(list(zip(x.tolist(), y.tolist())), fill=colour, width=2)
        draw.text((width - right - 190, top + 4 + 14 * i), f"{key}: {metrics[key][1][-1]:.4g}", fill=colour)
    if title:
        draw.text((left, 2), title, fill=(0, 0, 0))
    return np.asarray(img)


def write_training_curves(workdir, out: Optional[pathlib.Path] = None, keys: Sequence[str] = DEFAULT_KEYS) -> pathlib.Path:
    """Draws ``WORKDIR/metrics.jsonl`` to ``out`` (default ``WORKDIR/curves.png``); returns its path."""
    from PIL import Image

    workdir = pathlib.Path(workdir)
    out = pathlib.Path(out) if out is not None else workdir / "curves.png"
    image = plot_curves(read_metrics(workdir / "metrics.jsonl"), keys, title=str(workdir))
    Image.fromarray(image).save(out)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Draws a training run's metrics.jsonl as a PNG.")
    parser.add_argument("workdir", type=pathlib.Path)
    parser.add_argument("--out", type=pathlib.Path, default=None, help="default WORKDIR/curves.png")
    parser.add_argument("--keys", nargs="+", default=list(DEFAULT_KEYS))
    args = parser.parse_args(argv)
    print(write_training_curves(args.workdir, args.out, args.keys))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
