"""Lift a fragile object: grasp it gently enough not to crush it and lift it off the table.

Scene: one fragile box (4 x 4 x 6 cm, 80 g) at a random position and heading.

Events (``info``): ``grip_force`` is the larger of the two pads' tactile normal forces (N);
``broken`` latches once it exceeds ``BREAK_FORCE`` (a full-strength grip does); ``lifted``
latches once the object's centre is ``LIFT_HEIGHT`` above its resting height. Success =
lifted and not broken.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from mla_jax.sim.scene import CameraSpec, GeomSpec, ObjectSpec
from mla_jax.sim.task_api import BoundTask, TaskInit
from mla_jax.sim.tasks import _common

BREAK_FORCE = 7.0  # newtons on either pad
LIFT_HEIGHT = 0.08  # metres
OBJECT_HALF = (0.02, 0.02, 0.03)
OBJECT_X = (0.42, 0.56)
OBJECT_Y = (-0.15, 0.15)
MAX_YAW = 0.5


# Main camera (see ``mla_jax.sim.tasks``): elevation 45 deg, azimuth 60 deg, 1.3 m from a point 0.1 m
# over the table, fitted so the objects and the low gripper fill the 64 x 64 image.
CAMERA = CameraSpec("front", pos=(0.95, 0.791, 1.019), lookat=(0.49, -0.005, 0.1), fovy=20.8)


class LiftFragile(BoundTask):
    name = "lift_fragile"
    num_arms = 1
    instruction = "gently lift the fragile box"
    episode_length = 80
    camera = CAMERA

    def __init__(self):
        self.objects = (
            ObjectSpec(
                "fragile",
                (GeomSpec("box", OBJECT_HALF, rgba=(0.95, 0.85, 0.55, 1), mass=0.08, friction=(1.5, 0.005, 0.0001),
                          name="fragile_box"),),
                pos=(0.5, 0.0, OBJECT_HALF[2]),
            ),
        )

    def lookup(self, model, scene) -> dict:
        b = scene.object_body_ids["fragile"]
        return dict(body=b, adr=_common.free_joint_qpos_adr(model, b))

    def init(self, key, model, scene) -> TaskInit:
        ids = self.ids
        k_pos, k_yaw = jax.random.split(key)
        xy = _common.uniform(k_pos, (OBJECT_X[0], OBJECT_Y[0]), (OBJECT_X[1], OBJECT_Y[1]))
        qpos = jnp.asarray(scene.home_qpos, jnp.float32)
        qpos = _common.place_free_body(
            qpos, ids["adr"], jnp.array([xy[0], xy[1], OBJECT_HALF[2]]),
            jax.random.uniform(k_yaw, (), minval=-MAX_YAW, maxval=MAX_YAW),
        )
        info = {
            "grip_force": jnp.zeros((), jnp.float32),
            "max_grip_force": jnp.zeros((), jnp.float32),
            "broken": jnp.zeros((), bool),
            "lifted": jnp.zeros((), bool),
        }
        return TaskInit(qpos=qpos, qvel=jnp.zeros((model.nv,), jnp.float32), info=info)

    def update_info(self, info, data, tactile):
        grip = jnp.maximum(tactile[0, 0], tactile[0, 6])
        broken = info["broken"] | (grip > BREAK_FORCE)
        lifted = info["lifted"] | (data.xpos[self.ids["body"], 2] > OBJECT_HALF[2] + LIFT_HEIGHT)
        return {
            "grip_force": grip,
            "max_grip_force": jnp.maximum(info["max_grip_force"], grip),
            "broken": broken,
            "lifted": lifted,
        }

    def success(self, info, data):
        del data
        return info["lifted"] & ~info["broken"]

    def progress(self, info, data):
        height = data.xpos[self.ids["body"], 2] - OBJECT_HALF[2]
        raised = jnp.clip(height / LIFT_HEIGHT, 0.0, 1.0)
        return jnp.where(info["broken"], 0.0, jnp.maximum(raised, info["lifted"].astype(jnp.float32)))
