"""Next-keyframe prediction figures of a post-trained checkpoint (numpy + imageio + Pillow text).

The post-training stage trains :class:`mla_jax.model.decoders.FutureDecoders` on the policy's
last hidden states to predict the next keyframe's image, point cloud and tactile reading. This
module runs that trained forward on samples of a rig RLDS dataset (the post stage's data
pipeline, which gives ``Batch.future`` targets) and writes, per sample, a PNG:

    row 1: current image | predicted next image | true next image | tactile bars (pred vs true)
    row 2: predicted cloud | true cloud (both projected with the sample's camera, coloured by
           depth) | top view (world x-y) | side view (world x-z), predicted red over true blue

with a footer of the sample's numbers, plus ``predictions.json`` of per-sample metrics:
image MSE / PSNR (all pixels) and foreground MSE against the true next image, Chamfer-L2
(:func:`mla_jax.geometry.chamfer_l2`) between the predicted cloud and the true next cloud,
tactile MSE, and the same numbers for the "nothing moves" baseline (the current frame as the
prediction) for scale.

The forward is the training objective's (:mod:`mla_jax.training.objective`): the stage's
modules from :func:`build_modules`, the stage's input masking (:func:`stage_observation`), the
policy on one copy of the batch with noised actions, the decoders on its last hidden states.
The decoders cross-attend to every token including the noisy action slots, so the noise matters:
by default every sample is at the last diffusion timestep (x_t is essentially pure noise, as at
the start of inference, so the true actions leak nothing); ``noise_timestep=None`` draws
timesteps like training does.

Shapes (B samples, H = W = the model's image size, A arms, N points, G x M predicted points):
``image`` f32[B, H, W, 3] in [0, 1] (clipped), ``points`` f32[B, G*M, 3] world frame,
``tactile`` f32[B, A, 12] (the scaled values the model sees).
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import pathlib
from typing import Any, Optional, Sequence

import numpy as np

from mla_jax.types import TACTILE_DIM_PER_ARM

log = logging.getLogger(__name__)

_BG = 255
_PRED = np.array([220, 50, 40], np.uint8)  # predicted points / bars
_TRUE = np.array([40, 90, 220], np.uint8)  # true points / bars
# viridis anchors (dark = near / low, yellow = far / high)
_CMAP = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], np.float32)
PAD = 4  # pixels between panels
TITLE_H = 14  # pixels of a panel's title bar
FOOTER_H = 42  # pixels of the metrics footer (three text lines)
COLUMNS = 4


class NotPostTrainedError(ValueError):
    """The checkpoint has no trained future decoders (its stage is not 'post')."""


@dataclasses.dataclass
class PostCheckpoint:
    """What the prediction forward needs from a post-training checkpoint."""

    path: pathlib.Path
    step: int
    train_config: Any  # ml_collections.ConfigDict of the run
    model: Any  # MLAConfig
    modules: Any  # mla_jax.training.objective.TrainModules
    params: dict  # {'policy': ..., 'decoders': ..., maybe 'heads': ...} (raw Flax params)
    statistics: Optional[dict]  # {dataset name: DatasetStatistics} or None
    tokenizer: Any  # text tokenizer or None


def load_post_checkpoint(path) -> PostCheckpoint:
    """A post-training workdir (its latest step) or ``checkpoints/<step>`` folder -> PostCheckpoint.

    Like :func:`mla_jax.training.checkpoints.load_checkpoint`, but also keeps the decoders'
    parameters and the run's training config (from which the modules are rebuilt). Raises
    :class:`NotPostTrainedError` naming the checkpoint and its stage when it has no decoders.
    """
    from mla_jax.model.config import MLAConfig
    from mla_jax.training import checkpoints as ckpt_lib
    from mla_jax.training.objective import build_modules

    params, meta, step, _ = ckpt_lib.read_weights(path)
    saved = meta["train_config"]
    stage = saved.get("stage", "?")
    where = f"{pathlib.Path(path)} (step {step})"
    if stage != "post":
        raise NotPostTrainedError(
            f"checkpoint {where} is from training stage {stage!r}: next-keyframe predictions need a "
            "post-trained checkpoint (stage 'post', which trains the future decoders)")
    train_cfg = _with_defaults(saved)
    model = MLAConfig.from_dict(meta["model_config"])
    modules = build_modules(train_cfg, model)
    if not modules.uses_future or "decoders" not in params:
        raise NotPostTrainedError(
            f"checkpoint {where} is from stage 'post' but has no future decoders "
            f"(params hold {sorted(params)}; the future loss weights are "
            f"{train_cfg.loss.future_image_weight}/{train_cfg.loss.future_point_cloud_weight}/"
            f"{train_cfg.loss.future_tactile_weight})")
    return PostCheckpoint(
        path=pathlib.Path(path), step=step, train_config=train_cfg, model=model, modules=modules,
        params=params, statistics=ckpt_lib._stats_from_json(meta.get("dataset_statistics")),
        tokenizer=ckpt_lib.deserialize_tokenizer(meta.get("tokenizer")))


def _with_defaults(saved: dict):
    """The run's saved config over today's defaults of its stage (keys added since keep defaults)."""
    import ml_collections

    from mla_jax.training.config import default_config

    def merge(node, values):
        for key, value in values.items():
            if isinstance(value, dict) and key in node and isinstance(node[key], ml_collections.ConfigDict):
                merge(node[key], value)
            else:
                with node.unlocked():
                    node[key] = tuple(value) if isinstance(value, list) else value

    config = default_config(saved["stage"])
    merge(config, saved)
    return config


def unpatchify(patches, image_size: int, patch_size: int) -> np.ndarray:
    """Inverse of :func:`mla_jax.losses.future.patchify`: f32[B, P, p*p*3] -> f32[B, H, W, 3]."""
    patches = np.asarray(patches)
    b = patches.shape[0]
    n, p = image_size // patch_size, patch_size
    x = patches.reshape(b, n, n, p, p, 3).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, image_size, image_size, 3)


def make_predict_fn(ckpt: PostCheckpoint, noise_timestep: Optional[int] = -1):
    """A jitted ``(params, batch, rng) -> decoder outputs`` (``FutureDecoders``' dict).

    noise_timestep: -1 (default) the last diffusion timestep; an int t >= 0 that timestep; None
    draws t ~ U{0..T-1} per sample as the training objective does.
    """
    import jax
    import jax.numpy as jnp

    from mla_jax.losses import diffusion as diffusion_lib
    from mla_jax.model.diffusion import q_sample
    from mla_jax.training.objective import stage_observation

    modules = ckpt.modules
    schedule = modules.schedule
    num_t = schedule.num_train_steps
    if noise_timestep is not None:
        t_fixed = num_t - 1 if noise_timestep < 0 else int(noise_timestep)
        if not 0 <= t_fixed < num_t:
            raise ValueError(f"noise_timestep={noise_timestep} outside [0, {num_t})")

    @jax.jit
    def predict(params, batch, rng):
        obs = stage_observation(batch.observation, modules.config.inputs)
        actions = batch.actions
        if noise_timestep is None:
            noised = diffusion_lib.noise_actions(rng, schedule, actions, 1)
            x_t, t = noised.noisy_actions, noised.timesteps
        else:
            t = jnp.full((actions.shape[0],), t_fixed, jnp.int32)
            x_t = q_sample(schedule, actions.astype(jnp.float32), t,
                           jax.random.normal(rng, actions.shape, jnp.float32))
        out = modules.policy.apply({"params": params["policy"]}, obs, x_t, t)
        return modules.decoders.apply({"params": params["decoders"]}, out.last_hidden, out.token_mask)

    return predict


def predict(ckpt: PostCheckpoint, batch, *, seed: int = 0, noise_timestep: Optional[int] = -1,
            predict_fn=None) -> dict[str, np.ndarray]:
    """Runs the decoders on a numpy ``Batch`` -> numpy dict (shapes in the module docstring).

    Keys: ``image`` (clipped to [0, 1]), ``image_raw`` (unclipped), ``points``, ``pc_centers``
    f32[B, G, 3], ``pc_local`` f32[B, G, M, 3], ``tactile``.
    """
    import jax

    fn = predict_fn or make_predict_fn(ckpt, noise_timestep)
    out = jax.device_get(fn(ckpt.params, jax.tree.map(np.asarray, batch), jax.random.PRNGKey(seed)))
    m = ckpt.model
    raw = unpatchify(out["image"], m.image_size, m.patch_size).astype(np.float32)
    centers = np.asarray(out["pc_centers"], np.float32)
    local = np.asarray(out["pc_local"], np.float32)
    b, g, k, _ = local.shape
    return {
        "image": np.clip(raw, 0.0, 1.0), "image_raw": raw,
        "points": (centers[:, :, None, :] + local).reshape(b, g * k, 3),
        "pc_centers": centers, "pc_local": local,
        "tactile": np.asarray(out["tactile"], np.float32),
    }


# ----------------------------------------------------------------------------------------------
# data


def dataset_name(data_dir) -> str:
    """``<root>/mla_rig_<task>/<version>`` -> ``mla_rig_<task>`` (TFDS version dirs)."""
    path = pathlib.Path(data_dir).expanduser()
    return path.parent.name if path.name[:1].isdigit() else path.name


def task_name(data_dir) -> str:
    from mla_jax.sim.rlds_writer import DATASET_PREFIX

    name = dataset_name(data_dir)
    return name[len(DATASET_PREFIX):] if name.startswith(DATASET_PREFIX) else name


def default_data_dirs(ckpt: PostCheckpoint) -> list[str]:
    """The datasets the checkpoint's run trained on: ``data.dataset_dirs``, else its rig demos.

    Demos are not generated here; a missing default set raises FileNotFoundError.
    """
    from mla_jax.sim import rlds_writer

    data = ckpt.train_config.data
    if data.get("synthetic", False):
        raise FileNotFoundError(f"checkpoint {ckpt.path} was trained on synthetic batches: give a dataset dir")
    dirs = [d for d in str(data.get("dataset_dirs", "")).split(",") if d]
    if dirs:
        return dirs
    from mla_jax.sim.tasks import TASK_NAMES, get_task

    root = pathlib.Path(data.get("demos_dir", "~/.cache/mla_jax/demos")).expanduser()
    tasks = [t for t in str(data.get("demo_tasks", "")).split(",") if t] or [
        t for t in TASK_NAMES if get_task(t).num_arms == ckpt.model.num_arms]  # as training's default_demos
    found = [str(root / rlds_writer.dataset_name(t) / rlds_writer.DATASET_VERSION) for t in tasks]
    found = [d for d in found if (pathlib.Path(d) / "dataset_info.json").exists()]
    if not found:
        raise FileNotFoundError(f"none of the demonstrations checkpoint {ckpt.path} trained on ({tasks} "
                                f"under {root}) exist: give a dataset dir")
    return found


def load_samples(ckpt: PostCheckpoint, data_dir, num_samples: int, *, split: str = "train"):
    """The first ``num_samples`` samples with a next keyframe, in dataset order (no shuffling).

    Returns ``(Batch of numpy with B <= num_samples, statistics source 'checkpoint'|'dataset')``.
    Normalization statistics come from the checkpoint when it has the dataset's, else from the
    dataset itself (logged).
    """
    import jax

    from mla_jax import data as data_lib
    from mla_jax.training.data import data_config, text_tokenizer

    cfg, model = ckpt.train_config, ckpt.model
    dcfg = data_config(cfg, model, [str(data_dir)])
    name = dcfg.datasets[0].name
    stats, source = None, "checkpoint"
    if ckpt.statistics and name in ckpt.statistics:
        stats = {name: ckpt.statistics[name]}
    else:
        log.warning("checkpoint %s has no normalization statistics for %s: using the dataset's own",
                    ckpt.path, name)
        stats, source = data_lib.dataset_statistics(dcfg), "dataset"
    tok = ckpt.tokenizer or text_tokenizer(cfg, model)
    it = data_lib.make_dataset(
        dcfg, split=split, batch_size=1, seed=0, text_tokenizer=tok, image_size=model.image_size,
        num_points=model.num_points, num_arms=model.num_arms, action_horizon=model.action_horizon,
        stage="post", process_index=0, process_count=1, statistics=stats, shuffle=False, repeat=False)
    rows = []
    for b in it:
        if bool(np.asarray(b.future.present)[0]):
            rows.append(b)
            if len(rows) == num_samples:
                break
    if not rows:
        raise ValueError(f"dataset {data_dir} has no sample with a next keyframe")
    return jax.tree.map(lambda *x: np.concatenate(x, 0), *rows), source


# ----------------------------------------------------------------------------------------------
# metrics


def image_mse(pred: np.ndarray, true: np.ndarray, mask: Optional[np.ndarray] = None) -> float:
    """pred, true: f32[H, W, 3]; mask: bool[H, W] or None -> mean squared error over (masked) pixels."""
    err = np.square(np.asarray(pred, np.float64) - np.asarray(true, np.float64))
    if mask is None:
        return float(err.mean())
    m = np.asarray(mask, bool)
    return float(err[m].mean()) if m.any() else 0.0


def psnr(mse: float, peak: float = 1.0) -> float:
    """10 log10(peak^2 / mse) in dB (capped at 100 dB for a perfect match)."""
    return float(min(10.0 * math.log10(peak * peak / mse), 100.0)) if mse > 0 else 100.0


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Chamfer-L2 of two clouds f32[N, 3], f32[M, 3] with :func:`mla_jax.geometry.chamfer_l2`."""
    from mla_jax.geometry import chamfer_l2

    return float(chamfer_l2(np.asarray(a, np.float32)[None], np.asarray(b, np.float32)[None])[0])


def sample_metrics(pred: dict, batch, i: int) -> dict:
    """Numbers of sample i (``pred`` from :func:`predict`, ``batch`` its numpy Batch)."""
    fut, obs = batch.future, batch.observation
    true_img, fg = np.asarray(fut.image[i]), np.asarray(fut.foreground[i])
    img_mse = image_mse(pred["image"][i], true_img)
    tac_mse = float(np.mean(np.square(pred["tactile"][i].astype(np.float64) - fut.tactile[i])))
    copy_mse = image_mse(obs.image[i], true_img)
    return {
        "image_mse": img_mse,
        "image_psnr_db": psnr(img_mse),
        "image_mse_foreground": image_mse(pred["image"][i], true_img, fg),
        "point_cloud_chamfer_l2": chamfer(pred["points"][i], fut.point_cloud[i]),
        "tactile_mse": tac_mse,
        "baseline_current_frame": {
            "image_mse": copy_mse,
            "image_psnr_db": psnr(copy_mse),
            "image_mse_foreground": image_mse(obs.image[i], true_img, fg),
            "point_cloud_chamfer_l2": chamfer(obs.point_cloud[i], fut.point_cloud[i]),
            "tactile_mse": float(np.mean(np.square(obs.tactile[i].astype(np.float64) - fut.tactile[i]))),
        },
    }


# ----------------------------------------------------------------------------------------------
# drawing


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


# ----------------------------------------------------------------------------------------------
# the whole job


def write_predictions(checkpoint, out_dir, *, data_dirs: Optional[Sequence[str]] = None, num_samples: int = 4,
                      seed: int = 0, noise_timestep: Optional[int] = -1) -> dict:
    """Figures ``<out_dir>/<task>_<i>.png`` and ``<out_dir>/predictions.json`` for each dataset.

    checkpoint: a post-training workdir or ``checkpoints/<step>`` folder (or a loaded
    :class:`PostCheckpoint`); data_dirs: TFDS version dirs (default: what the run trained on);
    num_samples: per dataset. Returns the JSON's content: ``{'checkpoint', 'step',
    'noise_timestep', 'samples': [{'task', 'index', 'png', 'future_present', metrics...}]}``
    and, under the key ``'arrays'`` (not written to JSON), per task the predictions and the
    batch the numbers were computed from.
    """
    from mla_jax.evaluation.video import write_png

    ckpt = checkpoint if isinstance(checkpoint, PostCheckpoint) else load_post_checkpoint(checkpoint)
    dirs = list(data_dirs) if data_dirs else default_data_dirs(ckpt)
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    fn = make_predict_fn(ckpt, noise_timestep)
    samples, arrays = [], {}
    for d in dirs:
        task = task_name(d)
        batch, stats_source = load_samples(ckpt, d, num_samples)
        pred = predict(ckpt, batch, seed=seed, predict_fn=fn)
        arrays[task] = {"pred": pred, "batch": batch}
        obs, fut = batch.observation, batch.future
        for i in range(obs.image.shape[0]):
            m = sample_metrics(pred, batch, i)
            fig = render_figure(obs.image[i], pred["image"][i], fut.image[i], pred["points"][i],
                                fut.point_cloud[i], obs.intrinsics[i], obs.extrinsics[i],
                                pred["tactile"][i], fut.tactile[i], m, title=f"{task} #{i}")
            png = write_png(out_dir / f"{task}_{i}.png", fig)
            samples.append({"task": task, "index": i, "dataset": str(d), "png": png.name,
                            "future_present": bool(fut.present[i]), "statistics": stats_source, **m})
    report = {"checkpoint": str(ckpt.path), "step": ckpt.step,
              "noise_timestep": "training draw" if noise_timestep is None else
              (ckpt.modules.schedule.num_train_steps - 1 if noise_timestep < 0 else noise_timestep),
              "samples": samples}
    (out_dir / "predictions.json").write_text(json.dumps(report, indent=1))
    return {**report, "arrays": arrays}
