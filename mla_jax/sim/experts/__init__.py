"""Scripted experts for the rig's tasks, by task name: ``make_expert(env) -> Expert``.

The machinery (``ExpertState``, ``Expert``, waypoint helpers, ``make_expert_rollout``) is in
``mla_jax.sim.experts.base``; each task's expert is a module here with the task's name that
defines ``make_expert(env) -> Expert``.
"""
from __future__ import annotations

import importlib

from mla_jax.errors import UnknownNameError

from mla_jax.sim.experts.base import (  # noqa: F401  (the package's public API)
    BLIND_RULES,
    ActionNoise,
    Expert,
    ExpertState,
    ExpertTrajectory,
    advance,
    blind_rule,
    expert_episodes,
    initial_expert_state,
    make_expert_rollout,
    move_action,
    select,
    tcp,
    wrap_angle,
    wrap_half,
    wrap_quarter,
)

# task name -> module defining make_expert(env)
EXPERT_MODULES = {
    "press_stamp": "mla_jax.sim.experts.press_stamp",
    "press_stamp_hidden": "mla_jax.sim.experts.press_stamp",
    "lift_fragile": "mla_jax.sim.experts.lift_fragile",
    "lift_fragile_hidden": "mla_jax.sim.experts.lift_fragile",
    "wipe_board": "mla_jax.sim.experts.wipe_board",
    "wipe_board_hidden": "mla_jax.sim.experts.wipe_board",
    "place_dish_rack": "mla_jax.sim.experts.place_dish_rack",
    "bimanual_lift": "mla_jax.sim.experts.bimanual_lift",
}


# tasks whose success rests on hidden physics that touch reveals, with a touch-blind expert
BLIND_EXPERTS = ("press_stamp_hidden", "wipe_board_hidden", "lift_fragile_hidden")


def make_expert(env, *, blind: bool | str = False) -> Expert:
    """The scripted expert of ``env``'s task (looked up by the task's name). ``blind``: a touch-blind
    variant (its force-triggered decisions replaced by the nominal episode's), which measures how
    much the task needs touch; the tasks in ``BLIND_EXPERTS`` have them, one per rule in
    ``BLIND_RULES`` ("depth", also ``True``: hold the nominal press depth; "offset": command the
    nominal press step for a fixed time)."""
    name = env.task.name
    if name not in EXPERT_MODULES:
        raise UnknownNameError(f"no scripted expert for task {name!r}; experts exist for {sorted(EXPERT_MODULES)}")
    module = importlib.import_module(EXPERT_MODULES[name])
    rule = blind_rule(blind)
    if rule is None:
        return module.make_expert(env)
    if name not in BLIND_EXPERTS:
        raise UnknownNameError(f"no touch-blind expert for task {name!r}; tasks with one: {', '.join(BLIND_EXPERTS)}")
    return module.make_expert(env, blind=rule)
