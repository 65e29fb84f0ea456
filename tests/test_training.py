"""Training machinery: optimizer, freezing, init_from merge, resume, stage chaining, guards.

The step runs on a tiny stand-in policy (tests/training_standin.py) so that these tests check the
machinery in seconds; tests/test_training_policy.py runs the real MLAPolicy through it.
"""
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mla_jax.training import checkpoints, optimizer
from mla_jax.training.config import default_config, model_config, validate
from mla_jax.training.loop import NonFiniteLossError, train
from mla_jax.training.state import merge_params
from training_standin import StandinPolicy


def tiny_config(stage, workdir, **overrides):
    c = default_config(stage)
    c.model.preset = "tiny"
    c.steps = 4
    c.batch_size = 4
    c.data.synthetic = True
    c.workdir = str(workdir)
    c.log_every = 1
    c.save_every = 2
    c.progress_bar = False
    c.loss.diffusion_repeats = 2
    c.loss.pc_group_size = 8
    c.decoders.width = 32
    c.decoders.num_layers = 1
    c.optimizer.warmup_steps = 1
    for k, v in overrides.items():
        node = c
        *path, last = k.split(".")
        for p in path:
            node = node[p]
        node[last] = v
    return c


def run(config, **kw):
    return train(config, policy=StandinPolicy(model_config(config)), **kw)


def test_learning_rate_schedules():
    opt = default_config("sft").optimizer
    opt.learning_rate, opt.warmup_steps, opt.min_lr_ratio = 1.0, 10, 0.1
    opt.schedule = "constant"
    assert float(optimizer.learning_rate_schedule(opt, 100)(50)) == 1.0
    opt.schedule = "warmup_cosine"
    sched = optimizer.learning_rate_schedule(opt, 110)
    assert float(sched(0)) == 0.0 and float(sched(5)) == pytest.approx(0.5)
    assert float(sched(10)) == pytest.approx(1.0)
    # halfway through the cosine: lr = end + (peak - end) * (1 + cos(pi/2)) / 2
    assert float(sched(60)) == pytest.approx(0.1 + 0.9 * 0.5, rel=1e-5)
    assert float(sched(110)) == pytest.approx(0.1, rel=1e-5)
    opt.schedule = "bogus"
    with pytest.raises(ValueError, match="schedule"):
        optimizer.learning_rate_schedule(opt, 10)


def test_freeze_by_regex_zeroes_updates_and_clips():
    params = {"policy": {"image_tokenizer": {"kernel": jnp.ones(3)}, "backbone": {"w": jnp.ones(3)}}}
    opt = default_config("sft").optimizer
    opt.schedule, opt.learning_rate, opt.grad_clip = "constant", 0.1, 1.0
    opt.freeze = "image_tokenizer"
    labels = optimizer.freeze_labels(params, opt.freeze)
    assert labels["policy"]["image_tokenizer"]["kernel"] == "frozen"
    assert labels["policy"]["backbone"]["w"] == "trainable"
    tx = optimizer.make_optimizer(opt, 10, params)
    grads = jax.tree.map(lambda x: 100.0 * x, params)
    updates, _ = tx.update(grads, tx.init(params), params)
    np.testing.assert_array_equal(updates["policy"]["image_tokenizer"]["kernel"], 0.0)
    # Adam's first step moves each coordinate by lr (the sign of the clipped gradient)
    np.testing.assert_allclose(updates["policy"]["backbone"]["w"], -0.1, rtol=1e-4)
    opt.freeze = "."
    with pytest.raises(ValueError, match="freezes every parameter"):
        optimizer.make_optimizer(opt, 10, params)


def test_merge_params_reports_by_name_and_shape():
    fresh = {"a": {"w": jnp.zeros((2, 3))}, "b": jnp.zeros(4), "new": jnp.zeros(1)}
    loaded = {"a": {"w": jnp.ones((2, 3))}, "b": jnp.ones(5), "old": jnp.ones(2)}
    merged, report = merge_params(fresh, loaded)
    np.testing.assert_array_equal(merged["a"]["w"], 1.0)
    np.testing.assert_array_equal(merged["b"], 0.0)
    assert report["loaded"] == ["a/w"] and report["new"] == ["new"]
    assert report["mismatched"] == ["b: (5,) -> (4,)"] and report["unused"] == ["old"]


def test_config_validation_names_the_key():
    c = default_config("sft")
    c.data.anchors = "every"
    with pytest.raises(ValueError, match="config.data.anchors='every'"):
        validate(c)
    c.data.anchors = ""
    c.loss.diffusion_repeats = 0
    with pytest.raises(ValueError, match="diffusion_repeats"):
        validate(c)
    c.loss.diffusion_repeats = 1
    c.eval.noise_scale = 1.5
    with pytest.raises(ValueError, match=r"config.eval.noise_scale=1.5 must be in \[0, 1\]"):
        validate(c)
    with pytest.raises(ValueError, match="stage"):
        default_config("finetune")


def test_resume_matches_uninterrupted_run(tmp_path):
    full = run(tiny_config("pretrain", tmp_path / "full"))
    part = run(tiny_config("pretrain", tmp_path / "part"), stop_after=2)
    assert part["step"] == 2
    rest = run(tiny_config("pretrain", tmp_path / "part"))
    assert rest["step"] == 4 and len(rest["history"]) == 2
    np.testing.assert_allclose(part["history"] + rest["history"], full["history"], rtol=1e-6)
    for a, b in zip(jax.tree.leaves(full["state"].params), jax.tree.leaves(rest["state"].params)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    lines = (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in lines] == [1, 2, 3, 4]
    assert (tmp_path / "full" / "tensorboard").is_dir()
    assert (tmp_path / "full" / "curves.png").stat().st_size > 0  # drawn when the run ended
    # the checkpoint is self-describing
    config, params, stats, tok = checkpoints.load_checkpoint(tmp_path / "full")
    assert config == model_config(tiny_config("pretrain", tmp_path))
    assert set(params) == {"params"} and stats is None and tok is None
    assert checkpoints.load_policy_checkpoint(tmp_path / "full").inputs == ("image", "wrist_image", "state")  # pretrain's inputs
    saved = jax.tree.leaves(params["params"])
    np.testing.assert_allclose(saved[0], jax.tree.leaves(full["state"].params["policy"])[0])
    cfg_json = json.loads((tmp_path / "full" / "config.json").read_text())
    assert cfg_json["train"]["stage"] == "pretrain" and cfg_json["model"]["image_size"] == 28


def test_ema_decay_warmup_hand_formula():
    from mla_jax.training.state import ema_decay_at, update_ema

    got = np.asarray(ema_decay_at(jnp.array([0, 1, 20, 460, 10**6]), 0.999))
    np.testing.assert_allclose(got, [0.0, 1 - 2 ** -0.75, 1 - 21 ** -0.75, 1 - 461 ** -0.75, 0.999], rtol=1e-6)
    out = update_ema({"w": jnp.array([1.0, 2.0])}, {"w": jnp.array([3.0, 6.0])}, jnp.float32(0.25))
    np.testing.assert_allclose(out["w"], [0.25 * 1 + 0.75 * 3, 0.25 * 2 + 0.75 * 6])


def test_ema_of_weights_resumes_and_is_what_inference_loads(tmp_path):
    cfg = lambda d: tiny_config("pretrain", tmp_path / d, **{"optimizer.ema_decay": 0.9})
    full = run(cfg("full"))
    run(cfg("part"), stop_after=2)
    rest = run(cfg("part"))
    ema, params = full["state"].ema_params, full["state"].params
    # the average is restored on resume, so an interrupted run averages the same weights
    for a, b in zip(jax.tree.leaves(ema), jax.tree.leaves(rest["state"].ema_params)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    # it lags the trained weights (decays 0, 0.41, 0.56, 0.65 over the 4 steps)
    gap = max(float(np.abs(np.asarray(a) - np.asarray(b)).max()) for a, b in zip(jax.tree.leaves(ema), jax.tree.leaves(params)))
    assert gap > 1e-5
    loaded = checkpoints.load_policy_checkpoint(tmp_path / "full")
    assert loaded.ema
    for a, b in zip(jax.tree.leaves(loaded.params["params"]), jax.tree.leaves(ema["policy"])):
        np.testing.assert_allclose(a, b, rtol=1e-6)
    raw = checkpoints.load_policy_checkpoint(tmp_path / "full", ema=False)
    assert not raw.ema
    for a, b in zip(jax.tree.leaves(raw.params["params"]), jax.tree.leaves(params["policy"])):
        np.testing.assert_allclose(a, b, rtol=1e-6)
    assert loaded.noise_scale == 1.0  # the default sampler
    # a run without the average keeps and saves none; the sampling noise scale it asks for is recorded
    plain = run(tiny_config("pretrain", tmp_path / "plain", steps=2, **{"eval.noise_scale": 0.0}))
    plain_loaded = checkpoints.load_policy_checkpoint(tmp_path / "plain")
    assert plain["state"].ema_params is None and not plain_loaded.ema
    assert plain_loaded.noise_scale == 0.0
    with pytest.raises(ValueError, match="ema_decay"):
        validate(tiny_config("pretrain", tmp_path / "bad", **{"optimizer.ema_decay": 1.0}))


def test_stage_chaining_pretrain_sft_post(tmp_path):
    pre = run(tiny_config("pretrain", tmp_path / "pre", steps=2))
    sft = run(tiny_config("sft", tmp_path / "sft", steps=2, init_from=str(tmp_path / "pre")))
    rep = sft["init_report"]
    assert rep["mismatched"] == [] and rep["unused"] == []
    assert all(n.startswith("heads/") for n in rep["new"]) and rep["new"]
    assert {"contrastive", "contrastive/img_pc", "contrastive/tac_img", "contrastive/tac_pc"} <= set(sft["metrics"])
    post = run(tiny_config("post", tmp_path / "post", steps=2, init_from=str(tmp_path / "sft")))
    rep = post["init_report"]
    assert all(n.startswith("decoders/") for n in rep["new"]) and rep["new"]
    assert not any(n.startswith("heads/") for n in rep["new"])
    assert {"future/image", "future/point_cloud", "future/tactile"} <= set(post["metrics"])
    assert all(math.isfinite(v) for v in post["metrics"].values())
    # the SFT run started from the pretrained weights
    pre_w = pre["state"].params["policy"]["block1"]["kernel"]
    sft_loaded, _ = checkpoints.read_checkpoint(tmp_path / "sft" / "checkpoints" / "2", items=("params",))
    assert sft_loaded["params"]["policy"]["block1"]["kernel"].shape == pre_w.shape


def test_pretrain_masks_the_modalities_it_does_not_feed(tmp_path):
    from mla_jax.training.objective import stage_observation
    from mla_jax.training.data import synthetic_batch

    obs = synthetic_batch(model_config(tiny_config("pretrain", tmp_path)), 2, 0, 0).observation
    staged = stage_observation(obs, ("image", "state"))
    assert not np.asarray(staged.point_cloud_present).any() and not np.asarray(staged.tactile_present).any()
    assert float(jnp.abs(staged.point_cloud).max()) == 0.0
    assert np.asarray(staged.image_present).all()


def test_non_finite_loss_stops_with_a_clear_message(tmp_path):
    c = tiny_config("pretrain", tmp_path / "nan", **{"optimizer.learning_rate": float("inf"),
                                                     "optimizer.schedule": "constant"})
    with pytest.raises(NonFiniteLossError, match="non-finite loss at step"):
        run(c)


def test_augmentation_reaches_the_train_step_and_changes_only_the_inputs(tmp_path):
    plain = run(tiny_config("sft", tmp_path / "plain"))
    aug = run(tiny_config("sft", tmp_path / "aug", **{"augment.image_shift": 3, "augment.point_jitter": 0.01,
                                                        "augment.state_noise": 0.1}))
    assert all(np.isfinite(aug["history"]))
    # same data, same noise draws: only the perturbed inputs can make the losses differ
    assert not np.allclose(plain["history"], aug["history"], rtol=1e-6)
    again = run(tiny_config("sft", tmp_path / "aug2", **{"augment.image_shift": 3, "augment.point_jitter": 0.01,
                                                          "augment.state_noise": 0.1}))
    np.testing.assert_allclose(again["history"], aug["history"], rtol=1e-6)  # drawn from the step's rng
