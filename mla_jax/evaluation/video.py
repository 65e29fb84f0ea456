"""Episode videos with the tactile signals drawn beside the camera frames (numpy + imageio).

The tactile panel plots, per arm, the normal force of the left and right pad (``F_n``,
indices 0 and 6 of the 12-value layout in ``mla_jax.types``) and their tangential force
(``F_t``, indices 1 and 7) as traces over the episode, with a cursor at the current frame,
so contact events (a stamp pressing, a grip tightening) are visible next to the image.
"""
from __future__ import annotations

import pathlib

import imageio.v3 as iio
import numpy as np

from mla_jax.types import TACTILE_DIM_PER_ARM

# (index in the 12-value per-arm layout, RGB colour)
_TRACES = ((0, (230, 60, 60)), (6, (60, 110, 230)), (1, (240, 170, 50)), (7, (60, 190, 120)))


def _panel(tactile: np.ndarray, t: int, height: int, width: int, scale: float) -> np.ndarray:
    """Draws the traces of ``tactile: f32[T, A, 12]`` up to frame t into a uint8[height, width, 3] panel."""
    num_steps, num_arms, _ = tactile.shape
    panel = np.full((height, width, 3), 255, np.uint8)
    rows_per_arm = height // num_arms
    xs = np.linspace(0, width - 1, max(num_steps, 2)).astype(int)
    for arm in range(num_arms):
        top = arm * rows_per_arm
        bottom = top + rows_per_arm - 1
        panel[bottom, :] = 200
        for index, colour in _TRACES:
            # a diverged simulation reads NaN: drawn at zero rather than crashing the report
            values = np.clip(np.nan_to_num(tactile[: t + 1, arm, index] / scale), 0.0, 1.0)
            ys = (bottom - values * (rows_per_arm - 2)).astype(int)
            panel[ys, xs[: t + 1]] = colour
        panel[top:bottom, xs[t]] = 120
    return panel


def tactile_video_frames(frames: np.ndarray, tactile: np.ndarray, force_scale: float | None = None) -> np.ndarray:
    """Frames ``uint8[T, H, W, 3]`` and ``tactile f32[T, A, 12]`` -> ``uint8[T, H, W + W, 3]``.

    ``force_scale`` (newtons at the panel's top) defaults to the episode's largest force.
    """
    frames = np.asarray(frames)
    tactile = np.asarray(tactile, np.float32)
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be uint8[T, H, W, 3], got shape {frames.shape}")
    if tactile.ndim != 3 or tactile.shape[-1] != TACTILE_DIM_PER_ARM or tactile.shape[0] != frames.shape[0]:
        raise ValueError(f"tactile must be f32[T={frames.shape[0]}, A, 12], got shape {tactile.shape}")
    if frames.dtype != np.uint8:
        frames = (np.clip(frames, 0.0, 1.0) * 255).astype(np.uint8)
    finite = np.nan_to_num(np.abs(tactile[..., [0, 1, 6, 7]]), nan=0.0, posinf=0.0)
    scale = force_scale or max(float(finite.max()), 1e-6)
    _, height, width, _ = frames.shape
    return np.stack(
        [np.concatenate([f, _panel(tactile, t, height, width, scale)], axis=1) for t, f in enumerate(frames)]
    )


def write_video(path: str | pathlib.Path, frames: np.ndarray, fps: int = 10) -> pathlib.Path:
    """Writes ``uint8[T, H, W, 3]`` frames as a GIF (or any format imageio infers from the suffix)."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        iio.imwrite(path, frames, duration=int(1000 / fps), loop=0)
    else:
        iio.imwrite(path, frames, fps=fps)
    return path


def write_png(path: str | pathlib.Path, image: np.ndarray) -> pathlib.Path:
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if image.dtype != np.uint8:
        image = (np.clip(image, 0.0, 1.0) * 255).astype(np.uint8)
    iio.imwrite(path, image)
    return path
