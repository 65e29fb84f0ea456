"""Lift a long, heavy box with both arms: each hand pinches one of its end handles and the two
lift together, keeping it level.

Scene (two arms, at y = +0.3 and y = -0.3): one box of 10 x 36 x 6 cm lying across the
workspace centre line with its long axis near world y, with a T-shaped handle standing on its
top at each end (``HANDLE_OFFSET`` = 15 cm from the centre along the long axis): a 4 cm wide
stem, pinched across the box's local x, under a 6 cm wide cap that rests on the pads' tops
once the box hangs in the hand (a friction grip alone creeps under a heavy load, as
``press_stamp``'s knob also shows). 1.5 kg in all. Random position and heading. The body
origin is the centre of the box body (``BOX_HALF[2]`` above the table at rest); its local z is
the box's up.

Why one arm cannot do it (by construction):

* the handles are the only graspable features: the box body is 10 cm across and 36 cm long,
  wider than the gripper's 8 cm opening both ways, and its bottom rests on the table;
* a handle is ``HANDLE_OFFSET`` from the centre of mass, so a one-hand lift must resist a
  moment ``M g HANDLE_OFFSET`` (2.2 N m) about the pinch axis. The pads' normal forces on the
  stem are parallel to that axis, so only their friction opposes it: at most ``2 mu N r`` =
  0.2 N m with mu = 1, N <= kp * 2 cm / 2 = 8 N per pad (the finger servo squeezing the 4 cm
  stem with the fully-closed command; the fingers' equality coupling splits its force between
  the pads) and r = 1.35 cm (a pad's half-diagonal). The cap resting on the pad tops adds at
  most its load times a pad's half-width, ``M g * 0.9 cm`` = 0.13 N m. So the box pivots in
  the hand and about its far end on the table; with the far end on the table, the centre
  raised ``LIFT_HEIGHT`` means a tilt of 27 degrees or more, beyond ``MAX_TILT``. Two hands,
  one on each handle, carry half the weight each with no moment and keep the box level.

Events (``info``): ``grip_force`` f32[2] is each arm's weaker pad normal force (tactile, N);
``held`` bool[2] latches once an arm's ``grip_force`` passes ``HOLD_FORCE``; ``height`` is the
box centre's rise above its resting height and ``tilt`` the angle (rad) between the box's up
axis and world z; ``max_tilt`` is the largest tilt seen; ``max_level_height`` the largest
height reached while level (tilt < ``MAX_TILT``); ``done`` latches once the box is raised
``LIFT_HEIGHT`` while level. Success = ``done``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mla_jax.sim.scene import CameraSpec, GeomSpec, ObjectSpec
from mla_jax.sim.task_api import BoundTask, TaskInit
from mla_jax.sim.tasks import _common

LIFT_HEIGHT = 0.08  # metres the box centre must rise
MAX_TILT = float(np.deg2rad(15.0))  # radians between the box's up axis and world z
HOLD_FORCE = 3.0  # newtons on both pads of an arm: that hand holds a handle
BOX_HALF = (0.05, 0.18, 0.03)
BOX_MASS = 1.36
STEM_HALF = (0.02, 0.025, 0.0175)  # pinched across its x extent (4 cm)
CAP_HALF = (0.03, 0.025, 0.006)  # overhangs the stem by 1 cm on both pinched sides
STEM_MASS = 0.04
CAP_MASS = 0.03
HANDLE_OFFSET = 0.15  # handle centres at local y = +-HANDLE_OFFSET
STEM_Z = BOX_HALF[2] + STEM_HALF[2]  # stem centre above the body origin (local z)
CAP_Z = STEM_Z + STEM_HALF[2] + CAP_HALF[2]
GRASP_Z = STEM_Z + STEM_HALF[2] - 0.013  # tcp height on the stem (local z): pad tops 3 mm under the cap
BOX_X = (0.46, 0.54)
BOX_Y = (-0.03, 0.03)
MAX_YAW = 0.3  # heading of the box's long axis away from world y


# Main camera (see ``mla_jax.sim.tasks``): elevation 45 deg, azimuth 30 deg, 1.3 m from a point 0.1 m
# over the table, fitted so the objects and the low gripper fill the 64 x 64 image.
CAMERA = CameraSpec("front", pos=(1.286, 0.45, 1.019), lookat=(0.49, -0.01, 0.1), fovy=25.1)


class BimanualLift(BoundTask):
    name = "bimanual_lift"
    num_arms = 2
    instruction = "lift the long box with both hands and keep it level"
    episode_length = 40
    camera = CAMERA
    # the 48 deepest of 120 candidate contacts; at most 32 touch at once in the expert's episodes
    # (keys 0..99; 100 / 100 succeed capped), and a control step costs 1.4x less
    max_contact_points = 48

    def __init__(self):
        wood = (0.62, 0.45, 0.25, 1)
        grip = (0.2, 0.2, 0.25, 1)
        geoms = [GeomSpec("box", BOX_HALF, rgba=wood, mass=BOX_MASS, name="box_body")]
        for k, sign in enumerate((1.0, -1.0)):
            y = sign * HANDLE_OFFSET
            geoms += [
                GeomSpec("box", STEM_HALF, pos=(0, y, STEM_Z), rgba=grip, mass=STEM_MASS, name=f"box_stem{k}"),
                GeomSpec("box", CAP_HALF, pos=(0, y, CAP_Z), rgba=grip, mass=CAP_MASS, name=f"box_cap{k}"),
            ]
        self.objects = (ObjectSpec("box", tuple(geoms), pos=(0.5, 0.0, BOX_HALF[2])),)

    def lookup(self, model, scene) -> dict:
        """The ids this task reads (static ints); ``bind`` stores them as ``ids``."""
        b = scene.object_body_ids["box"]
        return dict(body=b, adr=_common.free_joint_qpos_adr(model, b))

    def init(self, key, model, scene) -> TaskInit:
        ids = self.ids
        k_pos, k_yaw = jax.random.split(key)
        xy = _common.uniform(k_pos, (BOX_X[0], BOX_Y[0]), (BOX_X[1], BOX_Y[1]))
        qpos = jnp.asarray(scene.home_qpos, jnp.float32)
        qpos = _common.place_free_body(
            qpos, ids["adr"], jnp.array([xy[0], xy[1], BOX_HALF[2]]),
            jax.random.uniform(k_yaw, (), minval=-MAX_YAW, maxval=MAX_YAW),
        )
        info = {
            "grip_force": jnp.zeros((2,), jnp.float32),
            "held": jnp.zeros((2,), bool),
            "height": jnp.zeros((), jnp.float32),
            "tilt": jnp.zeros((), jnp.float32),
            "max_tilt": jnp.zeros((), jnp.float32),
            "max_level_height": jnp.zeros((), jnp.float32),
            "done": jnp.zeros((), bool),
        }
        return TaskInit(qpos=qpos, qvel=jnp.zeros((model.nv,), jnp.float32), info=info)

    def update_info(self, info, data, tactile):
        b = self.ids["body"]
        grip = jnp.minimum(tactile[:, 0], tactile[:, 6])  # f32[2]
        height = data.xpos[b, 2] - BOX_HALF[2]
        tilt = jnp.arccos(jnp.clip(_common.body_up(data, b)[2], -1.0, 1.0))
        level = tilt < MAX_TILT
        return {
            "grip_force": grip,
            "held": info["held"] | (grip > HOLD_FORCE),
            "height": height,
            "tilt": tilt,
            "max_tilt": jnp.maximum(info["max_tilt"], tilt),
            "max_level_height": jnp.where(level, jnp.maximum(info["max_level_height"], height), info["max_level_height"]),
            "done": info["done"] | (level & (height > LIFT_HEIGHT)),
        }

    def success(self, info, data):
        del data
        return info["done"]

    def progress(self, info, data):
        del data
        held = jnp.mean(info["held"].astype(jnp.float32))
        raised = jnp.clip(info["max_level_height"] / LIFT_HEIGHT, 0.0, 1.0)
        return jnp.where(info["done"], 1.0, jnp.minimum(0.3 * held + 0.7 * raised, 1.0)).astype(jnp.float32)
