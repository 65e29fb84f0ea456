"""Next-keyframe prediction figures of a post-trained checkpoint (mla_jax.evaluation.predictions).

One tiny post checkpoint (real MLAPolicy + decoders, 2 steps on a 2-episode synthetic rig
dataset) is built once for the module; the figures, the JSON numbers (recomputed here with
numpy), the forward (against the training objective's future losses) and the non-post error
are checked on it.
"""
import json
import math
import re

import imageio.v3 as iio
import jax
import numpy as np
import pytest

import evaluate
from mla_jax.evaluation import figures as F
from mla_jax.evaluation import predictions as P
from mla_jax.training.config import model_config
from test_training import tiny_config

NUM_SAMPLES = 2


@pytest.fixture(scope="module")
def post_run(tmp_path_factory):
    from mla_jax.data.synthetic import write_rig_dataset
    from mla_jax.training.loop import train

    root = tmp_path_factory.mktemp("pred")
    data = write_rig_dataset(root / "rig", "push", num_episodes=2, image_size=28, num_points=64)
    c = tiny_config("post", root / "post", steps=2, **{
        "data.synthetic": False, "data.dataset_dirs": str(data), "data.shuffle_buffer": 8,
        "batch_size": 2, "mesh.data": 1})
    train(c)  # the real policy: the decoders read MLAPolicy's last hidden states
    out = root / "eval" / "predictions"
    result = P.write_predictions(root / "post", out, num_samples=NUM_SAMPLES)  # data: the run's
    return {"root": root, "data": str(data), "out": out, "result": result}


def test_figures_exist_have_the_layout_and_are_not_blank(post_run):
    out, result = post_run["out"], post_run["result"]
    samples = result["samples"]
    assert [(s["task"], s["index"]) for s in samples] == [("push", i) for i in range(NUM_SAMPLES)]
    arrays = result["arrays"]["push"]
    batch = arrays["batch"]
    s = F.panel_size(28)
    for i, sample in enumerate(samples):
        path = out / f"push_{i}.png"
        assert sample["png"] == path.name and path.exists()
        img = iio.imread(path)
        assert img.shape == F.figure_shape(28) + (3,) and img.dtype == np.uint8
        assert img.std() > 10 and len(np.unique(img.reshape(-1, 3), axis=0)) > 20
        # the first panel is the current image, upscaled
        top, left = F.PAD + F.TITLE_H, F.PAD
        current = img[top:top + s, left:left + s].astype(int)
        want = np.repeat(np.repeat(np.round(batch.observation.image[i] * 255), s // 28, 0), s // 28, 1)
        np.testing.assert_allclose(current, want, atol=1)
        # the true cloud's camera view has points drawn in it
        top2 = top + s + F.PAD + F.TITLE_H
        cloud = img[top2:top2 + s, left + s + F.PAD:left + 2 * s + F.PAD]
        assert (cloud != 255).any(axis=-1).sum() > 50


def test_json_numbers_are_finite_and_recompute(post_run):
    result = post_run["result"]
    written = json.loads((post_run["out"] / "predictions.json").read_text())
    assert written["samples"] == result["samples"] and written["step"] == 2
    pred, batch = result["arrays"]["push"]["pred"], result["arrays"]["push"]["batch"]
    fut = batch.future
    n = NUM_SAMPLES
    assert pred["image"].shape == (n, 28, 28, 3) and pred["tactile"].shape == (n, 1, 12)
    g, m = pred["pc_local"].shape[1:3]
    assert pred["points"].shape == (n, g * m, 3) and (g, m) == (4, 8)  # 64 // 16 groups of pc_group_size
    np.testing.assert_allclose(pred["points"].reshape(n, g, m, 3),
                               pred["pc_centers"][:, :, None] + pred["pc_local"], rtol=1e-6)
    assert pred["image"].min() >= 0 and pred["image"].max() <= 1
    for i, s in enumerate(result["samples"]):
        flat = [v for v in s.values() if isinstance(v, float)] + list(s["baseline_current_frame"].values())
        assert all(math.isfinite(v) for v in flat), s
        mse = np.mean((pred["image"][i].astype(np.float64) - fut.image[i]) ** 2)
        assert s["image_mse"] == pytest.approx(mse, rel=1e-9)
        assert s["image_psnr_db"] == pytest.approx(10 * np.log10(1 / mse), rel=1e-9)
        fg = fut.foreground[i]
        fg_mse = np.sum((pred["image"][i] - fut.image[i]) ** 2 * fg[..., None]) / (3 * fg.sum())
        assert s["image_mse_foreground"] == pytest.approx(fg_mse, rel=1e-5)
        d = np.sum((pred["points"][i][:, None].astype(np.float64) - fut.point_cloud[i][None]) ** 2, -1)
        assert s["point_cloud_chamfer_l2"] == pytest.approx(d.min(1).mean() + d.min(0).mean(), rel=1e-4)
        tac = np.mean((pred["tactile"][i].astype(np.float64) - fut.tactile[i]) ** 2)
        assert s["tactile_mse"] == pytest.approx(tac, rel=1e-6)
        assert s["future_present"] and s["statistics"] == "checkpoint"


def test_forward_is_the_training_objectives(post_run):
    """With training's noise draw, the predictions give the objective's own future losses."""
    from mla_jax.losses import future as future_lib
    from mla_jax.training.objective import build_modules, compute_losses

    ckpt = P.load_post_checkpoint(post_run["root"] / "post" / "checkpoints" / "2")
    batch = post_run["result"]["arrays"]["push"]["batch"]
    pred = P.predict(ckpt, batch, seed=3, noise_timestep=None)
    # unpatchify inverts the loss's patchify
    np.testing.assert_array_equal(
        P.unpatchify(future_lib.patchify(pred["image_raw"], 14), 28, 14), pred["image_raw"])
    cfg = ckpt.train_config
    cfg.loss.diffusion_repeats = 1  # copy 0 of the objective's tiled batch is then the whole batch
    modules = build_modules(cfg, ckpt.model)
    _, metrics = jax.jit(lambda p, b, r: compute_losses(modules, p, b, r))(
        ckpt.params, batch, jax.random.PRNGKey(3))
    fut, present = batch.future, batch.future.present
    tac = future_lib.tactile_future_loss(pred["tactile"], fut.tactile, present)
    np.testing.assert_allclose(tac, metrics["future/tactile"], rtol=1e-4)
    img = future_lib.image_future_loss(future_lib.patchify(pred["image_raw"], 14), fut.image,
                                       fut.foreground, present, 14)
    np.testing.assert_allclose(img, metrics["future/image"], rtol=1e-4)


def test_evaluate_cli_writes_predictions(post_run, tmp_path):
    assert evaluate.main(["--checkpoint", str(post_run["root"] / "post"), "--predictions", "1",
                          "--data", post_run["data"], "--out", str(tmp_path)]) == 0
    assert (tmp_path / "predictions" / "push_0.png").exists()
    report = json.loads((tmp_path / "predictions" / "predictions.json").read_text())
    assert len(report["samples"]) == 1 and report["samples"][0]["dataset"] == post_run["data"]


def test_non_post_checkpoint_is_refused_by_name_and_stage(tmp_path):
    # An SFT checkpoint in the training's on-disk layout, written directly (no step to compile).
    from types import SimpleNamespace

    from mla_jax.training.checkpoints import Checkpointer, make_meta

    c = tiny_config("sft", tmp_path / "sft")
    ckpt = Checkpointer(c.workdir, async_save=False)
    state = SimpleNamespace(params={"policy": {"w": np.zeros(2, np.float32)}, "heads": {"w": np.zeros(2, np.float32)}},
                            step=np.int32(1), opt_state={"mu": np.zeros(2, np.float32)}, rng=np.zeros(2, np.uint32),
                            ema_params=None)
    ckpt.save(1, state, make_meta(c, model_config(c), None, None, 1))
    ckpt.close()
    with pytest.raises(P.NotPostTrainedError,
                       match=re.escape(f"checkpoint {tmp_path / 'sft'} (step 1) is from training stage 'sft'")):
        P.write_predictions(tmp_path / "sft", tmp_path / "out", data_dirs=["unused"])
    assert not (tmp_path / "out").exists()
