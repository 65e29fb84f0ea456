"""The evaluation harness on the rig: evaluate.py's report, expert success through it, fused == Python loop.

Each full-episode program compiles for minutes on a small CPU, so only the CLI run is in the
default suite; the cross-checks against the rig's own expert rollout are ``slow``.
"""
import json

import imageio.v3 as iio
import jax
import numpy as np
import pytest

import evaluate
from mla_jax.evaluation import rollout
from mla_jax.sim.env import make_env
from mla_jax.sim.experts import make_expert, make_expert_rollout
from mla_jax.sim.tasks import get_task

TASK = "press_stamp"
EPISODES = 2


def test_evaluate_cli_report_recounts(tmp_path, capsys):
    evaluate.main(["--expert", "--tasks", TASK, "--episodes", "3", "--batch", "2", "--videos", "1",
                   "--video-size", "48", "--max-steps", "12", "--out", str(tmp_path)])
    report = json.loads((tmp_path / "report.json").read_text())
    task = report["tasks"][TASK]
    assert task["episodes"] == 3 == len(task["per_episode_success"])
    assert task["successes"] == sum(task["per_episode_success"])
    assert task["success_rate"] == pytest.approx(task["successes"] / 3)
    assert task["ci_low"] <= task["success_rate"] <= task["ci_high"]
    assert all(1 <= n <= 12 for n in task["per_episode_length"])
    assert task["mean_progress"] == pytest.approx(np.mean(task["per_episode_progress"]))
    # 12 control steps are too few to stamp: the report must not claim success
    assert task["successes"] == 0 and all(p < 1.0 for p in task["per_episode_progress"])
    assert TASK in capsys.readouterr().out
    # one video: 12 frames rendered 48 px high from the recorded positions, the tactile and
    # action panels beside them, linked from the HTML report
    (gif,) = (tmp_path / "videos").glob("*.gif")
    frames = iio.imread(gif)
    assert frames.shape[:3] == (12, 48, 3 * 48)
    assert gif.name in (tmp_path / "report.html").read_text()


def test_blind_expert_flag_is_checked():
    with pytest.raises(SystemExit):  # --blind selects an expert's variant
        evaluate.parse_args(["--checkpoint", "x", "--blind", "tactile", "--tasks", TASK])
    args = evaluate.parse_args(["--expert", "--blind", "tactile", "--tasks", "wipe_board_hidden"])
    assert (args.blind, args.blind_rule) == ("tactile", "depth")
    assert evaluate.parse_args(["--expert", "--blind", "tactile", "--blind-rule", "offset",
                                "--tasks", "wipe_board_hidden"]).blind_rule == "offset"
    with pytest.raises(SystemExit):  # a rule without --blind would silently run the touch expert
        evaluate.parse_args(["--expert", "--blind-rule", "offset", "--tasks", "wipe_board_hidden"])
    from mla_jax.errors import UnknownNameError

    with pytest.raises(UnknownNameError, match="no touch-blind expert for task 'press_stamp'; tasks with one: "
                                               "press_stamp_hidden, wipe_board_hidden, lift_fragile_hidden"):
        make_expert(make_env(get_task(TASK)), blind=True)
    with pytest.raises(ValueError, match=r"blind='force': a touch-blind expert's rule is one of \('depth', 'offset'\)"):
        make_expert(make_env(get_task("press_stamp_hidden")), blind="force")


@pytest.fixture(scope="module")
def env():
    return make_env(get_task(TASK))


@pytest.fixture(scope="module")
def keys():
    return jax.random.split(jax.random.PRNGKey(3), EPISODES)


@pytest.fixture(scope="module")
def fused_outcome(env, keys):
    run = rollout.make_fused_evaluation(env, rollout.expert_controller(env))
    return jax.device_get(run(keys, jax.random.PRNGKey(0)))


@pytest.mark.slow
def test_expert_through_harness_matches_expert_rollout(env, keys, fused_outcome):
    # the rig's own expert rollout (an independent scan) gives the per-episode ground truth
    _, traj = make_expert_rollout(env, make_expert(env), env.episode_length, observe=False)(keys)
    np.testing.assert_array_equal(np.asarray(fused_outcome.success), np.asarray(traj.success[:, -1]))
    np.testing.assert_allclose(np.asarray(fused_outcome.progress), np.asarray(traj.progress[:, -1]), atol=1e-6)
    succ = np.asarray(traj.success)
    first = np.where(succ.any(1), np.argmax(succ, axis=1) + 1, succ.shape[1])
    np.testing.assert_array_equal(np.asarray(fused_outcome.length), first)


@pytest.mark.slow
def test_python_loop_baseline_gives_the_same_outcomes(env, keys, fused_outcome):
    loop = rollout.run_python_loop(env, rollout.expert_controller(env), keys, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(loop.success, np.asarray(fused_outcome.success))
    np.testing.assert_array_equal(loop.length, np.asarray(fused_outcome.length))
    np.testing.assert_allclose(loop.progress, np.asarray(fused_outcome.progress), atol=1e-5)
