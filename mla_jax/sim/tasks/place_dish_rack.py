"""Place a plate in a dish rack: grasp it by its rim, rotate it upright, insert it in the rack's
slot until it touches the slot bottom, release it standing.

Scene: a plate (a 12 x 12 x 0.8 cm board, 50 g) lying flat on the table, with a rim (15 g)
raised on one edge, the part a top-down gripper can pinch (the board's 8 mm thickness faces
up, out of its reach): a 2.8 cm thick bar the pads close on, in a notch between two end
blocks and under a cap that overhangs the pads, so the held plate rests on the pads in
every direction of load (MuJoCo's soft friction lets a load held by friction alone creep
through the grip: a plain bar slipped out during the roll). And a dish rack: a base (the
slot bottom, 1 cm high, 9 cm long) carrying two 4 cm walls 5 cm long that leave a 1.6 cm
slot (4 mm of play on each side of the board). Plate and rack lie on opposite sides of the
workspace centre line (which side is random), at random positions and headings. Held by
its rim and rolled a quarter turn about the gripper's closing axis (Euler roll), the board
hangs vertical beside the fingers, its bottom edge 6 cm under them, ready to go down into
the slot. Released there it tips onto a wall top, about 11 degrees from vertical (the rim
sits on one face), and stays.

Frames: the plate's origin is the board's centre, local z its face normal, the rim on its
-x edge. The rack's origin is the slot's centre on the table, local x along the slot.

Contacts (kept few, since MJX pays for every candidate pair each substep): the board
collides with the table, the pads, the hand and the rack; the rim only with the pads and
the hand; the rack only with the board. The rack stands on x/y slide joints and a yaw
hinge, heavily damped, so the key can place it (``qpos``) while it stays put under contact,
without a costly rack/table contact.

Events (``info``): ``bottom_force`` is the board/rack-base normal force (N), the contact the
gripper feels when the plate reaches the slot bottom; ``grip_force`` the larger pad normal
force. Latched flags: ``lifted`` (board centre ``LIFT_HEIGHT`` above the table),
``upright`` (lifted with its face normal within ``UPRIGHT_TOL`` of horizontal),
``inserted`` (upright, inside the slot's bounds, its bottom edge below the wall tops),
``touched`` (inserted and ``bottom_force`` past ``TOUCH_FORCE``), ``placed`` (standing in
the slot, down on its bottom, released by both pads and at rest). Success = ``placed``
and the board still standing in the slot.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from mla_jax.sim.scene import CameraSpec
from mla_jax.sim.task_api import BoundTask, TaskInit
from mla_jax.sim.tasks import _common

PLATE_HALF = (0.06, 0.06, 0.004)  # board half-extents
PLATE_MASS = 0.05
# The rim: a bar along the board's -x edge, pinched across its thickness (plate x). A cap on
# top overhangs the pads and two end blocks flank them, so the held plate rests on the pads
# instead of hanging on friction alone (MuJoCo's soft friction lets a pinched load creep).
RIM_HALF = (0.014, 0.0195, 0.014)  # the bar
RIM_POS = (-PLATE_HALF[0] + RIM_HALF[0], 0.0, PLATE_HALF[2] + RIM_HALF[2])  # in the plate frame
RIM_TOP = PLATE_HALF[2] + 2 * RIM_HALF[2]  # over the board's centre
CAP_HALF = (RIM_HALF[0] + 0.005, RIM_HALF[1], 0.003)
STOP_HALF = (RIM_HALF[0] + 0.004, 0.004, RIM_HALF[2])
STOP_Y = 0.0155  # end-block centres: the notch between them is 2.3 cm for the 1.8 cm pads
RIM_MASS = 0.015  # split over bar, cap and end blocks
GRASP_POINT = (RIM_POS[0], 0.0, RIM_TOP - 0.0125)  # where the tcp closes: pad tops 2.5 mm under the cap

BASE_HALF = (0.045, 0.02, 0.005)
BASE_TOP = 2 * BASE_HALF[2]
SLOT_GAP = 0.016  # between the walls' inner faces
WALL_HALF = (0.025, 0.005, 0.02)
WALL_Y = SLOT_GAP / 2 + WALL_HALF[1]
WALL_TOP = BASE_TOP + 2 * WALL_HALF[2]

TOUCH_FORCE = 0.3  # newtons between the board and the slot bottom
LIFT_HEIGHT = 0.05  # metres of board-centre rise
UPRIGHT_TOL = math.radians(20.0)  # face normal within this of horizontal
REST_SPEED = 0.02  # m/s
REST_SPIN = 0.5  # rad/s
RELEASE_FORCE = 0.05  # newtons: a pad reading under this is "not touching"

PLATE_X = (0.47, 0.57)
PLATE_Y = (0.09, 0.15)  # |y| of the board's centre
RACK_X = (0.42, 0.56)
RACK_Y = (0.08, 0.15)
MAX_YAW = 0.4

_BOARD = 'contype="2" conaffinity="7" condim="3"'  # the rig's object bits
_RIM = 'contype="0" conaffinity="4" condim="3"'  # pads and hand only
_RACK = 'contype="8" conaffinity="2" condim="3"'  # the board only


def _f(*v) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def objects_xml() -> str:
    """The plate and the rack as a ``<worldbody>`` fragment (their own contact bits, see above)."""
    wall = lambda name, s: (
        f'<geom name="{name}" type="box" size="{_f(*WALL_HALF)}" pos="{_f(0, s * WALL_Y, BASE_TOP + WALL_HALF[2])}" '
        f'rgba="0.62 0.64 0.68 1" mass="0.5" friction="0.6 0.005 0.0001" {_RACK}/>'
    )
    rim_geom = lambda name, half, pos, mass: (
        f'<geom name="{name}" type="box" size="{_f(*half)}" pos="{_f(*pos)}" rgba="0.3 0.55 0.85 1" '
        f'mass="{mass}" friction="1.5 0.005 0.0001" {_RIM}/>'
    )
    rx, rz = RIM_POS[0], RIM_POS[2]
    rim = (
        rim_geom("plate_rim", RIM_HALF, RIM_POS, 0.4 * RIM_MASS)
        + rim_geom("plate_rim_cap", CAP_HALF, (rx, 0, RIM_TOP + CAP_HALF[2]), 0.3 * RIM_MASS)
        + rim_geom("plate_rim_stop_a", STOP_HALF, (rx, STOP_Y, rz), 0.15 * RIM_MASS)
        + rim_geom("plate_rim_stop_b", STOP_HALF, (rx, -STOP_Y, rz), 0.15 * RIM_MASS)
    )
    return (
        f'<body name="plate" pos="{_f(0.5, 0.12, PLATE_HALF[2])}"><freejoint name="plate_free"/>'
        f'<geom name="plate_board" type="box" size="{_f(*PLATE_HALF)}" rgba="0.95 0.95 0.92 1" '
        f'mass="{PLATE_MASS}" friction="1 0.005 0.0001" {_BOARD}/>'
        + rim
        + "</body>"
        # x/y slides (ref = the body's pose, so qpos is the world position) and a yaw hinge.
        + f'<body name="rack" pos="{_f(0.5, -0.12, 0)}">'
        + '<joint name="rack_x" type="slide" axis="1 0 0" ref="0.5" damping="100000" armature="1"/>'
        + '<joint name="rack_y" type="slide" axis="0 1 0" ref="-0.12" damping="100000" armature="1"/>'
        + '<joint name="rack_yaw" type="hinge" axis="0 0 1" damping="10000" armature="1"/>'
        + f'<geom name="rack_base" type="box" size="{_f(*BASE_HALF)}" pos="{_f(0, 0, BASE_HALF[2])}" '
        f'rgba="0.45 0.3 0.18 1" mass="1" friction="0.6 0.005 0.0001" {_RACK}/>'
        + wall("rack_wall_a", 1.0)
        + wall("rack_wall_b", -1.0)
        + "</body>"
    )


# Main camera (see ``mla_jax.sim.tasks``): elevation 45 deg, azimuth 60 deg, 1.3 m from a point 0.1 m
# over the table, fitted so the objects and the low gripper fill the 64 x 64 image.
CAMERA = CameraSpec("front", pos=(0.94, 0.841, 1.019), lookat=(0.48, 0.045, 0.1), fovy=23.2)


class PlaceDishRack(BoundTask):
    name = "place_dish_rack"
    num_arms = 1
    instruction = "put the plate upright in the dish rack"
    episode_length = 90
    camera = CAMERA
    # MJX solves the 32 deepest of the 66 contacts its collision functions emit; the expert's
    # episodes never have more than 24 touching at once (keys 0..99; 100 / 100 succeed capped),
    # and a control step costs 1.2x less
    max_contact_points = 32

    def __init__(self):
        self.objects = objects_xml()

    def lookup(self, model, scene) -> dict:
        """The ids this task reads (static ints); ``bind`` stores them as ``ids``."""
        b = scene.object_body_ids
        gid = lambda n: int(model.geom(n).id)
        plate_jnt = int(model.body_jntadr[b["plate"]])
        return dict(
            plate=b["plate"],
            rack=b["rack"],
            plate_adr=_common.free_joint_qpos_adr(model, b["plate"]),
            plate_dof=int(model.jnt_dofadr[plate_jnt]),
            rack_adr=int(model.jnt_qposadr[model.joint("rack_x").id]),  # x, y, yaw consecutive
            board=gid("plate_board"),
            rim=tuple(gid(n) for n in ("plate_rim", "plate_rim_cap", "plate_rim_stop_a", "plate_rim_stop_b")),
            base=gid("rack_base"),
            walls=(gid("rack_wall_a"), gid("rack_wall_b")),
        )

    def init(self, key, model, scene) -> TaskInit:
        ids = self.ids
        k_side, k_p, k_r, k_yp, k_yr = jax.random.split(key, 5)
        side = jnp.where(jax.random.bernoulli(k_side), 1.0, -1.0)
        p = _common.uniform(k_p, (PLATE_X[0], PLATE_Y[0]), (PLATE_X[1], PLATE_Y[1]))
        r = _common.uniform(k_r, (RACK_X[0], RACK_Y[0]), (RACK_X[1], RACK_Y[1]))
        plate_yaw = jax.random.uniform(k_yp, (), minval=-MAX_YAW, maxval=MAX_YAW)
        rack_yaw = jax.random.uniform(k_yr, (), minval=-MAX_YAW, maxval=MAX_YAW)
        qpos = jnp.asarray(scene.home_qpos, jnp.float32)
        qpos = _common.place_free_body(qpos, ids["plate_adr"], jnp.array([p[0], side * p[1], PLATE_HALF[2]]), plate_yaw)
        ra = ids["rack_adr"]
        qpos = qpos.at[ra : ra + 3].set(jnp.array([r[0], -side * r[1], rack_yaw]))
        info = {
            "bottom_force": jnp.zeros((), jnp.float32),
            "max_bottom_force": jnp.zeros((), jnp.float32),
            "grip_force": jnp.zeros((), jnp.float32),
            "lifted": jnp.zeros((), bool),
            "upright": jnp.zeros((), bool),
            "inserted": jnp.zeros((), bool),
            "touched": jnp.zeros((), bool),
            "placed": jnp.zeros((), bool),
        }
        return TaskInit(qpos=qpos, qvel=jnp.zeros((model.nv,), jnp.float32), info=info)

    # ------------------------------------------------------------------------------------
    def plate_in_rack(self, data) -> jax.Array:
        """The board's centre in the rack frame (x along the slot, y across, z up). -> f32[3]"""
        ids = self.ids
        rot = data.xmat[ids["rack"]].reshape(3, 3)
        return rot.T @ (data.xpos[ids["plate"]] - data.xpos[ids["rack"]])

    def conditions(self, data) -> dict:
        """Instantaneous tests on the board's pose and motion (bool[] each): ``upright``,
        ``lifted``, ``in_slot`` (upright within the slot's bounds, bottom edge under the wall
        tops), ``down`` (on the slot bottom, or leaning there), ``resting``."""
        ids = self.ids
        normal = _common.body_up(data, ids["plate"])
        upright = jnp.abs(normal[2]) < math.sin(UPRIGHT_TOL)
        rel = self.plate_in_rack(data)
        in_bounds = (jnp.abs(rel[0]) < WALL_HALF[0]) & (jnp.abs(rel[1]) < SLOT_GAP / 2)
        height = data.xpos[ids["plate"], 2]
        dof = ids["plate_dof"]
        resting = (jnp.linalg.norm(data.qvel[dof : dof + 3]) < REST_SPEED) & (
            jnp.linalg.norm(data.qvel[dof + 3 : dof + 6]) < REST_SPIN
        )
        return dict(
            upright=upright,
            lifted=height > PLATE_HALF[2] + LIFT_HEIGHT,
            in_slot=upright & in_bounds & (height - PLATE_HALF[1] < WALL_TOP),
            down=height < BASE_TOP + PLATE_HALF[1] + 0.01,
            resting=resting,
        )

    def update_info(self, info, data, tactile):
        ids = self.ids
        c = self.conditions(data)
        grip = jnp.maximum(tactile[0, 0], tactile[0, 6])
        released = grip < RELEASE_FORCE
        force = _common.contact_normal_force(data, [ids["board"]], [ids["base"]])
        lifted = info["lifted"] | c["lifted"]
        upright = info["upright"] | (c["lifted"] & c["upright"])
        inserted = info["inserted"] | c["in_slot"]
        touched = info["touched"] | (c["in_slot"] & (force > TOUCH_FORCE))
        placed = info["placed"] | (c["in_slot"] & c["down"] & released & c["resting"])
        return {
            "bottom_force": force,
            "max_bottom_force": jnp.maximum(info["max_bottom_force"], force),
            "grip_force": grip,
            "lifted": lifted,
            "upright": upright,
            "inserted": inserted,
            "touched": touched,
            "placed": placed,
        }

    def success(self, info, data):
        # Placed once, and still standing in the slot (not knocked out afterwards).
        c = self.conditions(data)
        return info["placed"] & c["in_slot"] & c["down"]

    def progress(self, info, data):
        del data
        stages = ("lifted", "upright", "inserted", "touched", "placed")
        return sum(info[s].astype(jnp.float32) for s in stages) / len(stages)
