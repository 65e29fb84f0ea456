"""Which dataset's normalization a checkpoint's policy runs with (evaluation.bundle)."""
import pytest

from mla_jax.evaluation.bundle import choose_statistics, resolve_execute_steps
from mla_jax.training.checkpoints import CheckpointError

STATS = {"mla_rig_press_stamp": "press", "mla_rig_lift_fragile": "lift"}


def test_choose_statistics_by_name_task_or_the_only_one():
    assert choose_statistics(STATS, "ck", dataset="mla_rig_lift_fragile") == ("mla_rig_lift_fragile", "lift")
    assert choose_statistics(STATS, "ck", task="press_stamp") == ("mla_rig_press_stamp", "press")
    assert choose_statistics({"bridge": "b"}, "ck", task="press_stamp") == ("bridge", "b")
    assert choose_statistics(None, "ck") == ("", None)


def test_choose_statistics_refuses_to_guess():
    with pytest.raises(CheckpointError, match=r"ck has statistics for \['mla_rig_lift_fragile', 'mla_rig_press_stamp'\]: none for task 'wipe_board'"):
        choose_statistics(STATS, "ck", task="wipe_board")
    with pytest.raises(CheckpointError, match="choose one by its dataset name"):
        choose_statistics(STATS, "ck")
    with pytest.raises(CheckpointError, match="not 'bridge'"):
        choose_statistics(STATS, "ck", dataset="bridge")


def test_resolve_execute_steps():
    assert resolve_execute_steps(0, 8) == 4 and resolve_execute_steps(None, 1) == 1 and resolve_execute_steps(8, 8) == 8
    with pytest.raises(ValueError, match=r"execute_steps=9 must be in \[1, action_horizon=8\]"):
        resolve_execute_steps(9, 8)
