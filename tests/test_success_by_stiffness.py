"""scripts/success_by_stiffness.py: each evaluated episode's hidden stiffness, recovered from the
report's seed and batch, is the one the evaluator's reset drew; the bins cover the drawn range."""
import importlib.util
import json
import pathlib

import mla_jax  # noqa: F401
import jax
import numpy as np
import pytest

from mla_jax.evaluation.rollout import evaluation_keys
from mla_jax.sim.env import make_env
from mla_jax.sim.tasks import get_task

_SPEC = importlib.util.spec_from_file_location(
    "success_by_stiffness", pathlib.Path(__file__).resolve().parents[1] / "scripts" / "success_by_stiffness.py")
success_by_stiffness = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(success_by_stiffness)


def test_bins_are_equal_in_log_and_keep_both_ends():
    edges, which = success_by_stiffness.stiffness_bins(np.array([250.0, 499.0, 501.0, 1999.0, 2000.0]),
                                                       250.0, 2000.0, 3)
    np.testing.assert_allclose(edges, [250.0, 500.0, 1000.0, 2000.0])
    np.testing.assert_array_equal(which, [0, 0, 1, 2, 2])


SEED, EPISODES, BATCH = 3, 3, 2


def test_the_report_is_split_by_each_episodes_draw(tmp_path, capsys):
    k = success_by_stiffness.episode_stiffness("press_stamp_hidden", SEED, EPISODES, BATCH)
    assert k.shape == (EPISODES,) and len(set(k.tolist())) == EPISODES  # each episode its own draw
    assert ((250.0 <= k) & (k <= 2000.0)).all()
    report = {"meta": {"seed": SEED, "batch": BATCH, "reset_keys": "fresh"},
              "tasks": {"press_stamp_hidden": {"episodes": EPISODES, "per_episode_success": [True, False, True]}}}
    path = tmp_path / "report.json"
    path.write_text(json.dumps(report))
    assert success_by_stiffness.main([str(path), "--bins", "1"]) == 0
    assert "press_stamp_hidden: 2/3;  250-2000 N/m: 2/3" in capsys.readouterr().out
    report["meta"]["reset_keys"] = "demonstrations"
    path.write_text(json.dumps(report))
    with pytest.raises(SystemExit, match="demonstration keys"):
        success_by_stiffness.main([str(path)])


@pytest.mark.slow  # compiles the environment's reset (~40 s on 2 cores)
@pytest.mark.parametrize("task", ["press_stamp_hidden", "wipe_board_hidden"])
def test_the_recovered_stiffness_is_the_one_reset_draws(task):
    k = success_by_stiffness.episode_stiffness(task, SEED, EPISODES, BATCH)
    env = make_env(get_task(task))
    keys = np.concatenate([evaluation_keys(SEED, task, i, BATCH)[0] for i in range(2)])[:EPISODES]
    field = success_by_stiffness.HIDDEN_STIFFNESS[task][0]
    drawn = jax.jit(jax.vmap(env.reset))(keys).info[field]  # the episodes' own resets, physics and all
    np.testing.assert_allclose(k, np.asarray(drawn), rtol=1e-6)
