"""Episode videos with the tactile signals and the policy's actions drawn beside the frames.

The frames are rendered after the rollout from the recorded positions (:func:`render_view`), at
a viewing resolution of the user's choice (256 px by default) whatever the policy's camera
resolution, and only for the episodes shown.

The tactile panel plots, per arm, the normal force of the left and right pad (``F_n``,
indices 0 and 6 of the 12-value layout in ``mla_jax.types``) and their tangential force
(``F_t``, indices 1 and 7) as traces over the episode, with a cursor at the current frame,
so contact events (a stamp pressing, a grip tightening) are visible next to the image. The
action panel plots, per arm, the commanded hand motion (dx, dy, dz; the panel spans the rig's
+-5 cm per step) and the gripper command (0 closed, 1 open).
"""
from __future__ import annotations

import dataclasses
import pathlib

import imageio.v3 as iio
import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from mla_jax.sim import camera as camera_lib
from mla_jax.sim.control import MAX_DELTA_POS
from mla_jax.types import ACTION_DIM_PER_ARM, TACTILE_DIM_PER_ARM

VIEW_SIZE = 256  # pixels: the rendered frame's height

# (index in the 7-value per-arm action, colour, value -> [0, 1] on the panel)
_ACTION_TRACES = (
    (0, (230, 60, 60), lambda a: 0.5 + 0.5 * a / MAX_DELTA_POS),
    (1, (60, 190, 120), lambda a: 0.5 + 0.5 * a / MAX_DELTA_POS),
    (2, (60, 110, 230), lambda a: 0.5 + 0.5 * a / MAX_DELTA_POS),
    (6, (40, 40, 40), lambda a: a),
)

# (index in the 12-value per-arm layout, RGB colour)
_TRACES = ((0, (230, 60, 60)), (6, (60, 110, 230)), (1, (240, 170, 50)), (7, (60, 190, 120)))


def _trace_panel(values: np.ndarray, colours, t: int, height: int, width: int, *, midline: bool = False) -> np.ndarray:
    """Draws ``values: f32[T, A, S]`` (already scaled to [0, 1]; one row of traces per arm, one
    trace per series) up to frame t into a uint8[height, width, 3] panel with a cursor at t."""
    num_steps, num_arms, _ = values.shape
    panel = np.full((height, width, 3), 255, np.uint8)
    rows_per_arm = height // num_arms
    xs = np.linspace(0, width - 1, max(num_steps, 2)).astype(int)
    for arm in range(num_arms):
        top = arm * rows_per_arm
        bottom = top + rows_per_arm - 1
        panel[bottom, :] = 200
        if midline:
            panel[(top + bottom) // 2, :] = 235
        for series, colour in enumerate(colours):
            # a diverged simulation reads NaN: drawn at zero rather than crashing the report
            level = np.clip(np.nan_to_num(values[: t + 1, arm, series]), 0.0, 1.0)
            ys = (bottom - level * (rows_per_arm - 2)).astype(int)
            panel[ys, xs[: t + 1]] = colour
        panel[top:bottom, xs[t]] = 120
    return panel


def _panel(tactile: np.ndarray, t: int, height: int, width: int, scale: float) -> np.ndarray:
    """The tactile traces (``_TRACES``) of ``tactile: f32[T, A, 12]``, ``scale`` newtons at the top."""
    values = tactile[..., [index for index, _ in _TRACES]] / scale
    return _trace_panel(values, [colour for _, colour in _TRACES], t, height, width)


def _action_panel(actions: np.ndarray, t: int, height: int, width: int) -> np.ndarray:
    """The action traces (``_ACTION_TRACES``) of ``actions: f32[T, A*7]``, zero motion on the midline."""
    per_arm = actions.reshape(actions.shape[0], -1, ACTION_DIM_PER_ARM)
    values = np.stack([to_unit(per_arm[..., index]) for index, _, to_unit in _ACTION_TRACES], axis=-1)
    return _trace_panel(values, [colour for _, colour, _ in _ACTION_TRACES], t, height, width, midline=True)


def _positions(env, qpos: np.ndarray) -> np.ndarray:
    qpos = np.asarray(qpos, np.float32)
    nq = env.mj_model.nq
    if qpos.ndim != 2 or qpos.shape[1] != nq:
        raise ValueError(f"qpos must be f32[T, nq={nq}] for task {env.task.name!r}, got shape {qpos.shape}")
    return qpos


def _view_camera(env, size: int):
    if size < 1:
        raise ValueError(f"size must be a positive number of pixels, got {size}")
    cam = env.scene.main_camera
    return dataclasses.replace(cam, height=size, width=max(1, round(size * cam.width / cam.height)))


def _posed(env, q: jax.Array, m: mjx.Model | None = None) -> mjx.Data:
    """The simulation data of positions ``q`` in model ``m`` (default: the scene's): kinematics
    and cameras, no dynamics."""
    m = env.mjx_model if m is None else m
    return mjx.camlight(m, mjx.kinematics(m, mjx.make_data(m).replace(qpos=q)))


def _to_uint8(rgb: jax.Array) -> jax.Array:
    return jnp.round(jnp.clip(rgb, 0.0, 1.0) * 255.0).astype(jnp.uint8)  # as RigEnv.observe


def _frame_infos(info: dict | None, num_frames: int) -> list:
    """``info`` ({name: [T, ...]}) split into one dict per frame, or ``[None] * T`` without it."""
    if info is None:
        return [None] * num_frames
    lengths = {k: np.shape(v)[0] for k, v in info.items()}
    if any(n != num_frames for n in lengths.values()):
        raise ValueError(f"info must hold one entry per frame ({num_frames}), got lengths {lengths}")
    return [jax.tree_util.tree_map(lambda x: x[t], info) for t in range(num_frames)]


def _frame_model(env, info: dict | None) -> mjx.Model:
    return env.mjx_model if info is None else env.episode_model(info)


def render_view(env, qpos: np.ndarray, size: int = VIEW_SIZE, info: dict | None = None) -> np.ndarray:
    """Renders ``env``'s main camera at ``size`` pixels high for each of ``qpos: f32[T, nq]``
    (the positions an evaluation recorded, ``EpisodeOutcome.qpos``) -> ``uint8[T, size, W, 3]``,
    W keeping the camera's aspect. The camera's pose and field of view are the policy's; only
    the resolution differs. ``info`` ({name: [T, ...]}, ``EpisodeOutcome.info``): the task's
    events of each frame, which give its episode model (``RigEnv.episode_model``: what the
    policy's camera saw of wipe_board's wiped cells or a probe's colours); without it the scene's.
    """
    qpos = _positions(env, qpos)
    view, cam_id = _view_camera(env, size), env.scene.camera_ids[0]

    @jax.jit
    def frame(q, i):
        m = _frame_model(env, i)
        return _to_uint8(camera_lib.render(m, _posed(env, q, m), view, cam_id)[0])

    return np.stack([np.asarray(frame(q, i)) for q, i in zip(qpos, _frame_infos(info, len(qpos)))])


def render_observations(env, qpos: np.ndarray, size: int = VIEW_SIZE, info: dict | None = None) -> tuple:
    """For each of ``qpos: f32[T, nq]``: the main camera's image and depth at ``size`` pixels
    high, and the point cloud the policy's camera gives (``env``'s resolution and workspace).
    -> ``(uint8[T, size, W, 3], f32[T, size, W], [f32[N_t, 3]] * T)``, each cloud its kept points.
    ``info``: each frame's task events, for its episode model (as :func:`render_view`)."""
    qpos = _positions(env, qpos)
    view, cam_id = _view_camera(env, size), env.scene.camera_ids[0]
    cam = env.scene.main_camera

    @jax.jit
    def frame(q, i):
        m = _frame_model(env, i)
        d = _posed(env, q, m)
        rgb, depth, _, _ = camera_lib.render(m, d, view, cam_id)
        cloud, valid = camera_lib.camera_point_cloud(m, d, cam, cam_id, env.num_points, env.workspace)
        return _to_uint8(rgb), depth, cloud, valid

    images, depths, clouds = [], [], []
    for q, i in zip(qpos, _frame_infos(info, len(qpos))):
        image, depth, cloud, valid = jax.device_get(frame(q, i))
        images.append(image)
        depths.append(depth)
        # with fewer kept hits than points the cloud repeats its first point (all zeros with none)
        clouds.append(cloud[:0] if valid == 0 else np.unique(cloud, axis=0) if valid < cloud.shape[0] else cloud)
    return np.stack(images), np.stack(depths), clouds


def episode_video_frames(frames: np.ndarray, tactile: np.ndarray, actions: np.ndarray | None = None,
                         force_scale: float | None = None) -> np.ndarray:
    """Frames ``uint8[T, H, W, 3]``, ``tactile f32[T, A, 12]`` and optionally the commanded
    ``actions f32[T, A*7]`` -> ``uint8[T, H, W + W (+ W), 3]``: the frame, the tactile panel and
    the action panel side by side."""
    tiled = tactile_video_frames(frames, tactile, force_scale)
    if actions is None:
        return tiled
    actions = np.asarray(actions, np.float32)
    if actions.ndim != 2 or actions.shape[0] != tiled.shape[0] or actions.shape[1] % ACTION_DIM_PER_ARM:
        raise ValueError(f"actions must be f32[T={tiled.shape[0]}, A*7], got shape {actions.shape}")
    _, height, width, _ = frames.shape
    return np.stack([np.concatenate([f, _action_panel(actions, t, height, width)], axis=1)
                     for t, f in enumerate(tiled)])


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
