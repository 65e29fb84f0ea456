"""The rig's manipulation tasks, by name: ``get_task(name) -> Task``.

Each task implements ``mla_jax.sim.task_api.Task``: objects built from primitives, randomized
initial conditions from a key, an instruction, event tracking in ``info`` (force events such
as the stamp's press or the fragile box's break), a success predicate and a progress measure
in [0, 1]. Its scripted expert is ``mla_jax.sim.experts.make_expert(env)``.

* ``press_stamp``: pick a stamp, press it on paper past a contact-force threshold, lift it.
* ``press_stamp_hidden``: the same with a self-inking stamp whose hidden spring (250-2000 N/m)
  sets how deep a press must go: past 4 N, and never over 8 N (the print smudges).
* ``lift_fragile``: lift a box that breaks if either pad's normal force exceeds a limit.
* ``lift_fragile_hidden``: the same box with a hidden crush strength (its wall gives at 1.2-6 N) and
  a mass tied to it: the grip must stop where the pads feel the wall give, and be firm enough for
  a strong, heavy box.
* ``wipe_board``: pick a sprung eraser and wipe a row of marked cells; a cell clears only while
  the felt slides over it with a contact force inside [3, 8] N.
* ``wipe_board_hidden``: the same with a hidden per-episode felt stiffness (300-2400 N/m) and
  a narrower band, [3.5, 6.5] N: the press must follow the force the pads feel, not a height.
* ``place_dish_rack``: pinch a plate's rim, roll it upright, insert it in a rack slot until it
  touches the bottom, release it standing.
* ``bimanual_lift`` (two arms): lift a long 1.5 kg box by its end handles and keep it level
  (one hand cannot: the box pivots about its far end).

Each task sets its main ``camera`` (a ``CameraSpec``, 64 x 64) by one rule: the camera looks
down at 45 degrees from 1.3 m away at a point 0.1 m over the table, from the side at azimuth
60 degrees (30 for ``bimanual_lift``, whose two arms would otherwise hide each other), and its
aim point and field of view are the tightest that keep, 3 pixels inside the image, every
object over 4096 random initial conditions and 10 expert episodes and the gripper whenever it is
below 0.3 m. A side view keeps a held object visible between the fingers, which a view from
the front (+x, along the fingers' closing axis) hides behind the front finger. The gripper
at home (0.5 m up) is above the image.
"""
from __future__ import annotations

import importlib

from mla_jax.errors import UnknownNameError

_TASKS = {
    "press_stamp": ("mla_jax.sim.tasks.press_stamp", "PressStamp"),
    "press_stamp_hidden": ("mla_jax.sim.tasks.press_stamp", "PressStamp", {"hidden_physics": True}),
    "lift_fragile": ("mla_jax.sim.tasks.lift_fragile", "LiftFragile"),
    "lift_fragile_hidden": ("mla_jax.sim.tasks.lift_fragile", "LiftFragile", {"hidden_physics": True}),
    "wipe_board": ("mla_jax.sim.tasks.wipe_board", "WipeBoard"),
    "wipe_board_hidden": ("mla_jax.sim.tasks.wipe_board", "WipeBoard", {"hidden_physics": True}),
    "place_dish_rack": ("mla_jax.sim.tasks.place_dish_rack", "PlaceDishRack"),
    "bimanual_lift": ("mla_jax.sim.tasks.bimanual_lift", "BimanualLift"),
}
TASK_NAMES = tuple(_TASKS)
# The base tasks, one per scene (a variant such as wipe_board_hidden shares its base's scene and
# look): the rig's default demonstration set and what the per-scene checks cover.
DEFAULT_TASKS = tuple(name for name, entry in _TASKS.items() if len(entry) == 2)


def get_task(name: str, **kwargs):
    """A fresh instance of task ``name`` (keyword arguments go to its constructor)."""
    if name not in _TASKS:
        raise UnknownNameError(f"unknown task {name!r}; valid names: {', '.join(TASK_NAMES)}")
    module, cls, *preset = _TASKS[name]
    return getattr(importlib.import_module(module), cls)(**{**(preset[0] if preset else {}), **kwargs})
