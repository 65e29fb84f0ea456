"""Press a stamp onto a sheet of paper: pick the stamp, press until the contact force passes a
threshold, then lift it off.

Scene: a stamp (a 5 x 5 x 2 cm base with a 4.4 x 2.4 x 5 cm box handle, pinched across its 4.4 cm, under a 6 cm knob; its body origin is at
the centre of its printing face) and a free 10 x 10 cm sheet of paper, on opposite sides of
the workspace centre line (which side is random), both at random positions and headings.

Events (``info``): ``press_force`` is the current stamp-face/paper normal force (N);
``pressed`` latches once it passes ``PRESS_THRESHOLD``; ``lifted`` latches once the stamp is
carried ``LIFT_HEIGHT`` above the table; ``done`` latches once the stamp is ``LIFT_HEIGHT``
above the paper after a press. Success = ``done`` (the press event is required).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from mla_jax.sim.scene import CameraSpec, GeomSpec, ObjectSpec
from mla_jax.sim.task_api import BoundTask, TaskInit
from mla_jax.sim.tasks import _common

PRESS_THRESHOLD = 8.0  # newtons between the stamp face and the paper
LIFT_HEIGHT = 0.03  # metres
STAMP_BASE_HALF = (0.025, 0.025, 0.01)
STAMP_HANDLE_HALF = (0.022, 0.012, 0.025)  # pinched across its x extent
STAMP_CAP_HALF = (0.03, 0.012, 0.006)  # a knob on the handle: it rests on the pads, so a held stamp cannot slide down
GRASP_HEIGHT = 0.057  # handle point the fingers close on (pad tops 3 mm under the knob), above the stamp face
PAPER_HALF = (0.05, 0.05, 0.001)
STAMP_X = (0.42, 0.55)
PAPER_X = (0.42, 0.56)
SIDE_Y = (0.06, 0.15)  # |y| of either object
MAX_YAW = 0.4


# Main camera (see ``mla_jax.sim.tasks``): elevation 45 deg, azimuth 60 deg, 1.3 m from a point 0.1 m
# over the table, fitted so the objects and the low gripper fill the 64 x 64 image.
CAMERA = CameraSpec("front", pos=(0.955, 0.816, 1.019), lookat=(0.495, 0.02, 0.1), fovy=22.6)


class PressStamp(BoundTask):
    name = "press_stamp"
    num_arms = 1
    instruction = "press the stamp onto the paper"
    episode_length = 110
    camera = CAMERA

    def __init__(self):
        base_z = STAMP_BASE_HALF[2]
        handle_z = 2 * STAMP_BASE_HALF[2] + STAMP_HANDLE_HALF[2]
        cap_z = handle_z + STAMP_HANDLE_HALF[2] + STAMP_CAP_HALF[2]
        self.objects = (
            ObjectSpec(
                "stamp",
                (
                    GeomSpec("box", STAMP_BASE_HALF, pos=(0, 0, base_z), rgba=(0.75, 0.1, 0.1, 1), mass=0.04, name="stamp_face"),
                    GeomSpec(
                        "box", STAMP_HANDLE_HALF, pos=(0, 0, handle_z), rgba=(0.45, 0.28, 0.12, 1), mass=0.03,
                        friction=(2.0, 0.005, 0.0001), name="stamp_handle",  # a rubbery grip
                    ),
                    GeomSpec("box", STAMP_CAP_HALF, pos=(0, 0, cap_z), rgba=(0.45, 0.28, 0.12, 1), mass=0.01, name="stamp_knob"),
                ),
                pos=(0.5, -0.1, 0.0),
            ),
            ObjectSpec(
                "paper",
                (GeomSpec("box", PAPER_HALF, rgba=(0.96, 0.96, 0.93, 1), mass=0.02, name="paper_sheet"),),
                pos=(0.5, 0.1, PAPER_HALF[2]),
            ),
        )

    def lookup(self, model, scene) -> dict:
        """The ids this task reads (static ints); ``bind`` stores them as ``ids``."""
        b = scene.object_body_ids
        gid = lambda n: int(model.geom(n).id)
        return dict(
            stamp=b["stamp"],
            paper=b["paper"],
            stamp_adr=_common.free_joint_qpos_adr(model, b["stamp"]),
            paper_adr=_common.free_joint_qpos_adr(model, b["paper"]),
            face=gid("stamp_face"),
            sheet=gid("paper_sheet"),
        )

    def init(self, key, model, scene) -> TaskInit:
        ids = self.ids
        k_side, k_s, k_p, k_ys, k_yp = jax.random.split(key, 5)
        side = jnp.where(jax.random.bernoulli(k_side), 1.0, -1.0)
        s = _common.uniform(k_s, (STAMP_X[0], SIDE_Y[0]), (STAMP_X[1], SIDE_Y[1]))
        p = _common.uniform(k_p, (PAPER_X[0], SIDE_Y[0] + 0.01), (PAPER_X[1], SIDE_Y[1]))
        stamp_pos = jnp.array([s[0], side * s[1], 0.0])
        paper_pos = jnp.array([p[0], -side * p[1], PAPER_HALF[2]])
        qpos = jnp.asarray(scene.home_qpos, jnp.float32)
        qpos = _common.place_free_body(qpos, ids["stamp_adr"], stamp_pos, jax.random.uniform(k_ys, (), minval=-MAX_YAW, maxval=MAX_YAW))
        qpos = _common.place_free_body(qpos, ids["paper_adr"], paper_pos, jax.random.uniform(k_yp, (), minval=-MAX_YAW, maxval=MAX_YAW))
        info = {
            "press_force": jnp.zeros((), jnp.float32),
            "max_press_force": jnp.zeros((), jnp.float32),
            "pressed": jnp.zeros((), bool),
            "lifted": jnp.zeros((), bool),
            "done": jnp.zeros((), bool),
        }
        return TaskInit(qpos=qpos, qvel=jnp.zeros((model.nv,), jnp.float32), info=info)

    def update_info(self, info, data, tactile):
        del tactile
        ids = self.ids
        force = _common.contact_normal_force(data, [ids["face"]], [ids["sheet"]])
        pressed = info["pressed"] | (force > PRESS_THRESHOLD)
        stamp_z = data.xpos[ids["stamp"], 2]
        paper_top = data.xpos[ids["paper"], 2] + PAPER_HALF[2]
        lifted = info["lifted"] | (stamp_z > LIFT_HEIGHT)
        done = info["done"] | (pressed & (stamp_z > paper_top + LIFT_HEIGHT))
        return {
            "press_force": force,
            "max_press_force": jnp.maximum(info["max_press_force"], force),
            "pressed": pressed,
            "lifted": lifted,
            "done": done,
        }

    def success(self, info, data):
        del data
        return info["done"]

    def progress(self, info, data):
        del data
        press = jnp.clip(info["max_press_force"] / PRESS_THRESHOLD, 0.0, 1.0)
        return 0.25 * info["lifted"] + 0.5 * press + 0.25 * info["done"]
