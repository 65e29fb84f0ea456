"""Next-keyframe predictions of a post-trained checkpoint: the forward, samples, metrics, figures.

The post-training stage trains :class:`mla_jax.model.decoders.FutureDecoders` on the policy's
last hidden states to predict the next keyframe's image, point cloud and tactile reading. This
module runs that trained forward on samples of a rig RLDS dataset (the post stage's data
pipeline, which gives ``Batch.future`` targets) and writes, per sample, a PNG drawn by
:mod:`mla_jax.evaluation.figures` (the checkpoint is read by
:mod:`mla_jax.evaluation.post_checkpoint`), plus ``predictions.json`` of per-sample metrics:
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

import json
import logging
import math
import pathlib
from typing import Optional, Sequence

import numpy as np

from mla_jax.evaluation.figures import render_figure
from mla_jax.evaluation.post_checkpoint import NotPostTrainedError, PostCheckpoint, load_post_checkpoint  # noqa: F401

log = logging.getLogger(__name__)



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
    """The datasets the checkpoint's run trained on: ``data.dataset_dirs``, else its rig demos
    (``training.data.demo_dirs``). Demos are not generated here; a missing default set raises
    FileNotFoundError."""
    from mla_jax.training.data import demo_dirs

    data = ckpt.train_config.data
    if data.get("synthetic", False):
        raise FileNotFoundError(f"checkpoint {ckpt.path} was trained on synthetic batches: give a dataset dir")
    dirs = [d for d in str(data.get("dataset_dirs", "")).split(",") if d]
    if dirs:
        return dirs
    candidates = demo_dirs(ckpt.train_config)
    found = [str(d) for _, d in candidates if (d / "dataset_info.json").exists()]
    if not found:
        raise FileNotFoundError(f"none of the demonstrations checkpoint {ckpt.path} trained on "
                                f"({[str(d) for _, d in candidates]}) exist: give a dataset dir")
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
        state_dim=model.state_dim, wrist_image="wrist_image" in model.modalities, stage="post",
        process_index=0, process_count=1, statistics=stats, shuffle=False, repeat=False)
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
