"""Figures of next-keyframe predictions, drawn with numpy (and Pillow for text).

One figure per sample (:func:`render_figure`):

    row 1: current image | predicted next image | true next image | tactile bars (pred vs true)
    row 2: predicted cloud | true cloud (both projected with the sample's camera, coloured by
           depth) | top view (world x-y) | side view (world x-z), predicted red over true blue

with a footer of the sample's numbers. :mod:`mla_jax.evaluation.predictions` computes what is
drawn; :mod:`mla_jax.evaluation.video` writes the PNGs.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from mla_jax.types import TACTILE_DIM_PER_ARM

_BG = 255
_PRED = np.array([220, 50, 40], np.uint8)  # predicted points / bars
_TRUE = np.array([40, 90, 220], np.uint8)  # true points / bars
# viridis anchors (dark = near / low, yellow = far / high)
_CMAP = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], np.float32)
PAD = 4  # pixels between panels
TITLE_H = 14  # pixels of a panel's title bar
FOOTER_H = 42  # pixels of the metrics footer (three text lines)
COLUMNS = 4


def panel_size(image_size: int, min_size: int = 128) -> int:
    """Side of one square panel: the image size times the smallest integer reaching min_size."""
    return image_size * max(1, -(-min_size // image_size))


def figure_shape(image_size: int) -> tuple[int, int]:
    """(height, width) of a figure for a model of this image size."""
    s = panel_size(image_size)
    return (PAD + 2 * (TITLE_H + s + PAD) + FOOTER_H, PAD + COLUMNS * (s + PAD))


def _colormap(v: np.ndarray) -> np.ndarray:
    """v in [0, 1] -> uint8[..., 3] (viridis-like)."""
    x = np.clip(v, 0.0, 1.0) * (len(_CMAP) - 1)
    lo = np.floor(x).astype(int).clip(0, len(_CMAP) - 2)
    f = (x - lo)[..., None]
    return ((1 - f) * _CMAP[lo] + f * _CMAP[lo + 1]).astype(np.uint8)


def _dot(size: int) -> int:
    return max(3, size // 48)


def _splat(canvas: np.ndarray, rows, cols, colours, size: int) -> None:
    """Draws size x size squares (later points over earlier ones) into canvas uint8[S, S, 3]."""
    s = canvas.shape[0]
    rows = np.asarray(rows).astype(int)
    cols = np.asarray(cols).astype(int)
    colours = np.broadcast_to(np.asarray(colours, np.uint8), (len(rows), 3))
    for dr in range(size):
        for dc in range(size):
            r, c = rows + dr - size // 2, cols + dc - size // 2
            ok = (r >= 0) & (r < s) & (c >= 0) & (c < s)
            canvas[r[ok], c[ok]] = colours[ok]


def camera_view(points: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray, image_size: int,
                size: int, depth_range: tuple[float, float]) -> np.ndarray:
    """Points f32[N, 3] (world) projected with the sample's camera into uint8[size, size, 3].

    Intrinsics are for the model's image size and are scaled to ``size``; colour is camera depth
    over ``depth_range`` (near dark, far yellow); nearer points are drawn over farther ones.
    """
    canvas = np.full((size, size, 3), _BG, np.uint8)
    e = np.asarray(extrinsics, np.float64)
    cam = np.asarray(points, np.float64) @ e[:3, :3].T + e[:3, 3]
    z = cam[:, 2]
    front = z > 1e-6
    cam, z = cam[front], z[front]
    k = np.asarray(intrinsics, np.float64)
    scale = size / image_size
    u = (k[0, 0] * cam[:, 0] / z + k[0, 2]) * scale
    v = (k[1, 1] * cam[:, 1] / z + k[1, 2]) * scale
    lo, hi = depth_range
    order = np.argsort(-z)  # far first
    colours = _colormap((z - lo) / max(hi - lo, 1e-9))
    _splat(canvas, v[order], u[order], colours[order], _dot(size))
    return canvas


def ortho_view(pred: np.ndarray, true: np.ndarray, axes: tuple[int, int], size: int) -> np.ndarray:
    """Orthographic view of two clouds (axes = (horizontal, vertical) world axes, vertical up).

    Bounds (equal scale on both axes, 10% margin) cover the true cloud and the middle 96% of
    the predicted one (a few stray predictions do not shrink the picture); the true cloud is
    drawn blue, the prediction red over it.
    """
    canvas = np.full((size, size, 3), _BG, np.uint8)
    h, v = axes
    true = np.asarray(true, np.float64)
    pred = np.asarray(pred, np.float64)
    lo = np.minimum(true[:, [h, v]].min(0), np.percentile(pred[:, [h, v]], 2, axis=0))
    hi = np.maximum(true[:, [h, v]].max(0), np.percentile(pred[:, [h, v]], 98, axis=0))
    span = max(float((hi - lo).max()), 1e-6) * 1.2
    mid = (lo + hi) / 2
    dot = _dot(size)
    for pts, colour in ((true, _TRUE), (pred, _PRED)):
        x = (pts[:, h] - mid[0]) / span + 0.5
        y = (pts[:, v] - mid[1]) / span + 0.5
        inside = (x >= 0) & (x < 1) & (y >= 0) & (y < 1)
        _splat(canvas, ((1 - y) * size)[inside], (x * size)[inside], colour, dot)
    return canvas


def tactile_bars(pred: np.ndarray, true: np.ndarray, size: int) -> np.ndarray:
    """f32[A, 12] predicted and true tactile -> paired bars (pred red, true blue) around a zero line."""
    canvas = np.full((size, size, 3), _BG, np.uint8)
    p, t = np.asarray(pred, np.float64).ravel(), np.asarray(true, np.float64).ravel()
    scale = max(float(np.abs(np.concatenate([p, t])).max()), 1e-9)
    mid = size // 2
    canvas[mid, :] = 160
    slot = size / len(p)
    width = max(1, int(slot / 2) - 1)
    for j in range(len(p)):
        for k, (val, colour) in enumerate(((p[j], _PRED), (t[j], _TRUE))):
            c0 = int(j * slot) + k * width
            height = int(round(abs(val) / scale * (mid - 2)))
            r0, r1 = (mid - height, mid) if val >= 0 else (mid + 1, mid + 1 + height)
            canvas[r0:r1, c0:c0 + width] = colour
    if len(p) > TACTILE_DIM_PER_ARM:  # separate the arms
        for a in range(1, len(p) // TACTILE_DIM_PER_ARM):
            canvas[:, int(a * TACTILE_DIM_PER_ARM * slot)] = 200
    return canvas


def _upscale(image: np.ndarray, size: int) -> np.ndarray:
    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = (np.clip(img, 0.0, 1.0) * 255).round().astype(np.uint8)
    k = size // img.shape[0]
    return np.repeat(np.repeat(img, k, axis=0), k, axis=1)


def _text(canvas: np.ndarray, xy: tuple[int, int], text: str) -> None:
    """Writes text in place with Pillow's default font (nothing when Pillow is missing)."""
    try:
        from PIL import Image, ImageDraw
    except ImportError:  # pragma: no cover
        return
    img = Image.fromarray(canvas)
    ImageDraw.Draw(img).text(xy, text, fill=(0, 0, 0))
    canvas[...] = np.asarray(img)


def render_figure(current_image, pred_image, true_image, pred_points, true_points, intrinsics,
                  extrinsics, pred_tactile=None, true_tactile=None, metrics: Optional[dict] = None,
                  title: str = "") -> np.ndarray:
    """One sample's figure, uint8[:func:`figure_shape`(H)..., 3].

    Images f32[H, W, 3] in [0, 1] (or uint8); points f32[*, 3] world frame; intrinsics f32[3, 3]
    (for H x W) and extrinsics f32[4, 4] world -> camera of the current frame; tactile f32[A, 12].
    """
    image_size = int(np.asarray(current_image).shape[0])
    s = panel_size(image_size)
    height, width = figure_shape(image_size)
    fig = np.full((height, width, 3), _BG, np.uint8)
    true_points = np.asarray(true_points)
    z_true = (true_points @ np.asarray(extrinsics)[:3, :3].T + np.asarray(extrinsics)[:3, 3])[:, 2]
    depth_range = (float(z_true.min()), float(z_true.max()))
    empty = np.full((s, s, 3), _BG, np.uint8)
    tactile = empty if pred_tactile is None else tactile_bars(pred_tactile, true_tactile, s)
    rows = [
        [("current", _upscale(current_image, s)), ("predicted next", _upscale(pred_image, s)),
         ("true next", _upscale(true_image, s)), ("tactile pred/true", tactile)],
        [("pred cloud (camera)", camera_view(pred_points, intrinsics, extrinsics, image_size, s, depth_range)),
         ("true cloud (camera)", camera_view(true_points, intrinsics, extrinsics, image_size, s, depth_range)),
         ("top x-y pred/true", ortho_view(pred_points, true_points, (0, 1), s)),
         ("side x-z pred/true", ortho_view(pred_points, true_points, (0, 2), s))],
    ]
    for r, row in enumerate(rows):
        top = PAD + r * (TITLE_H + s + PAD)
        for c, (name, panel) in enumerate(row):
            left = PAD + c * (s + PAD)
            fig[top + TITLE_H:top + TITLE_H + s, left:left + s] = panel
            _text(fig, (left + 1, top + 1), name)
    footer = height - FOOTER_H
    if title:
        _text(fig, (PAD, footer + 1), f"{title}   [in brackets: the current frame as the prediction]"
              if metrics else title)
    if metrics:
        base = metrics.get("baseline_current_frame", {})
        b = lambda key, fmt: format(base[key], fmt) if key in base else "-"  # noqa: E731
        _text(fig, (PAD, footer + 14),
              f"image MSE {metrics['image_mse']:.4f} [{b('image_mse', '.4f')}]  "
              f"PSNR {metrics['image_psnr_db']:.1f} dB [{b('image_psnr_db', '.1f')}]  "
              f"foreground MSE {metrics['image_mse_foreground']:.4f} [{b('image_mse_foreground', '.4f')}]")
        _text(fig, (PAD, footer + 27),
              f"Chamfer-L2 {metrics['point_cloud_chamfer_l2']:.5f} [{b('point_cloud_chamfer_l2', '.5f')}]  "
              f"tactile MSE {metrics['tactile_mse']:.4f} [{b('tactile_mse', '.4f')}]")
    return fig
