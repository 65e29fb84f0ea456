"""Training on an RLDS dataset through the real data pipeline; the checkpoint carries its stats."""
import json

import numpy as np
import pytest

from mla_jax.training import checkpoints
from mla_jax.training.config import model_config
from mla_jax.training.data import make_source
from test_training import run, tiny_config


@pytest.fixture(scope="module")
def rig_dataset(tmp_path_factory):
    from mla_jax.data.synthetic import write_rig_dataset

    root = tmp_path_factory.mktemp("rig")
    return str(write_rig_dataset(root, "push", num_episodes=3, image_size=16, num_points=64))


@pytest.mark.slow  # TF pipeline + statistics + a compile: minutes on 2 CPUs
def test_train_on_rlds_saves_stats_and_tokenizer(tmp_path, rig_dataset):
    c = tiny_config("sft", tmp_path / "run", steps=2, **{"data.synthetic": False,
                                                         "data.dataset_dirs": rig_dataset,
                                                         "data.shuffle_buffer": 8, "batch_size": 2,
                                                         "mesh.data": 1})
    out = run(c)
    assert out["step"] == 2 and np.isfinite(out["metrics"]["loss"])
    config, params, stats, tok = checkpoints.load_checkpoint(tmp_path / "run")
    assert config == model_config(c)
    assert set(stats) == {"mla_rig_push"} and stats["mla_rig_push"].num_episodes == 3
    assert tok.kind == "byte_level"
    assert tok.encode("push") == [b + 3 for b in b"push"]  # byte-level ids are bytes + 3
    assert (tmp_path / "run" / "dataset_statistics.json").exists()
    # the normalization is exported in openpi's layout too, and a run can take it from there
    norm_stats = tmp_path / "run" / "assets" / "mla_rig_push" / "norm_stats.json"
    assert set(json.loads(norm_stats.read_text())["norm_stats"]) == {"actions", "state"}
    c2 = tiny_config("sft", tmp_path / "run2", steps=1, **{"data.synthetic": False, "data.dataset_dirs": rig_dataset,
                                                          "data.shuffle_buffer": 8, "batch_size": 2, "mesh.data": 1,
                                                          "data.statistics_file": str(norm_stats)})
    source = make_source(c2, model_config(c2))
    np.testing.assert_allclose(source.stats["mla_rig_push"].action.lo, stats["mla_rig_push"].action.lo, rtol=1e-6)
    assert source.stats["mla_rig_push"].num_transitions == 0  # taken from the file, not computed


@pytest.mark.slow
def test_resumed_source_skips_to_the_same_batch(rig_dataset, tmp_path):
    c = tiny_config("sft", tmp_path, **{"data.synthetic": False, "data.dataset_dirs": rig_dataset,
                                        "data.shuffle_buffer": 8, "batch_size": 2})
    model = model_config(c)
    src = make_source(c, model)
    batches = [next(src) for _ in range(3)]
    resumed = next(make_source(c, model, start=2))
    np.testing.assert_array_equal(resumed.actions, batches[2].actions)
    np.testing.assert_array_equal(resumed.observation.image, batches[2].observation.image)


def test_missing_dataset_dir_is_named(tmp_path):
    c = tiny_config("sft", tmp_path, **{"data.synthetic": False,
                                        "data.dataset_dirs": str(tmp_path / "nope" / "1.0.0")})
    with pytest.raises(FileNotFoundError, match="nope"):
        make_source(c, model_config(c))


def test_rig_preset_tokenizer_is_word_level_and_fits_its_text_slots(tmp_path):
    from mla_jax.errors import ConfigError
    from mla_jax.training.config import model_config
    from mla_jax.training.data import rig_instructions, text_tokenizer

    c = tiny_config("sft", tmp_path, **{"model.preset": "rig"})
    model = model_config(c)
    tok = text_tokenizer(c, model)
    lengths = [int(tok.batch_encode([i], model.max_text_len)[1].sum()) for i in rig_instructions()]
    assert lengths == [len(i.split()) for i in rig_instructions()] and max(lengths) <= model.max_text_len == 16
    c.data.tokenizer = "bytes"
    assert text_tokenizer(c, model).kind == "byte_level"
    # the slots can be set apart from the preset (the privileged ladder rung: 12 on the tiny preset)
    c.model.preset, c.model.max_text_len, c.data.tokenizer = "tiny", 12, "rig_words"
    short = model_config(c)
    assert short.max_text_len == 12 and short.prefix_len == model_config(tiny_config("sft", tmp_path)).prefix_len - 12
    c.data.tokenizer = "no_such_tokenizer"
    with pytest.raises(ConfigError, match="config.data.tokenizer='no_such_tokenizer'"):
        text_tokenizer(c, model)


def test_default_demo_dirs_follow_the_tasks_and_arms(tmp_path):
    from mla_jax.training.config import default_config
    from mla_jax.training.data import demo_dirs

    c = default_config("sft")
    c.data.demos_dir = str(tmp_path)
    c.model.num_arms = 2
    assert demo_dirs(c) == [("bimanual_lift", tmp_path / "mla_rig_bimanual_lift" / "1.0.0")]
    c.model.num_arms = 1
    assert [t for t, _ in demo_dirs(c)] == ["press_stamp", "lift_fragile", "wipe_board", "place_dish_rack"]
    c.data.demo_tasks = "press_stamp,stack_cups"
    with pytest.raises(ValueError, match=r"unknown rig tasks \['stack_cups'\]"):
        demo_dirs(c)
    c.data.demo_tasks = "bimanual_lift"
    with pytest.raises(ValueError, match="num_arms=1"):
        demo_dirs(c)


def test_keyframe_mode_reaches_the_pipeline_and_is_checked(tmp_path, rig_dataset):
    from mla_jax.errors import ConfigError
    from mla_jax.training.config import validate
    from mla_jax.training.data import data_config

    c = tiny_config("post", tmp_path, **{"data.synthetic": False, "data.dataset_dirs": rig_dataset})
    assert data_config(c, model_config(c), [rig_dataset]).keyframes.mode is None  # each dataset's default
    c.data.keyframe_mode = "dense"  # the future losses' adjacent-frames ablation
    assert data_config(c, model_config(c), [rig_dataset]).keyframes.mode == "dense"
    c.data.keyframe_mode = "every"
    with pytest.raises(ConfigError, match="config.data.keyframe_mode='every'; '' or one of peract, rig, dense"):
        validate(c)
