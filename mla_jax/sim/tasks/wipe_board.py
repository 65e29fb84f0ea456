"""Wipe a board clean: pick an eraser and wipe marked cells; a cell clears only when the eraser
slides over it pressed with a contact force inside a band.

Scene (an MJCF fragment, since the felt and the board need joints other than a free joint):

* ``eraser`` (free): a 4.4 x 2.4 x 4.4 cm box handle, pinched across its 4.4 cm (x), under a
  6 cm knob (as the stamp of ``press_stamp``), over a sprung felt block (6 x 3.6 x 2 cm,
  body ``eraser_felt``) on a slide joint along the handle's z: a preloaded spring
  (``FELT_STIFFNESS``) that compresses by up to ``FELT_TRAVEL`` before the block bottoms out
  on a stiff stop. The spring is the eraser's compliance: the felt/board normal force is
  ``FELT_PRELOAD + FELT_STIFFNESS * compression`` (plus the block's weight) over the travel,
  and past it the stop is rigid and the force jumps. The band [``FORCE_LOW``,
  ``FORCE_HIGH``] = [3, 8] N is compression 2.7 to 11 mm (a fixed height would do only if
  the board's height and the felt's place in the hand were known to a few millimetres: the
  tactile pads' shear, which carries the press force, is the direct signal). The eraser's
  body origin is the centre of the felt's wiping face at rest.
* ``board``: a white 18 x 7 cm box whose top face lies ``BOARD_TOP_Z`` (0.4 to 2.4 cm, random)
  above the table (its lower part sinks into the table, with which it does not collide),
  carrying ``NUM_CELLS`` dark 4 x 4 cm marked cells (visual-only geoms) in a row along its
  x axis (pitch ``CELL_PITCH``). So that ``init`` can place it, it sits on x, y, z slide
  joints and a yaw hinge, gravity-compensated and with ``BOARD_DAMPING`` on every joint: it
  is practically immovable (it creeps under 0.1 mm/s under a 10 N push). Its body origin is
  the centre of its top face.

Initial condition (from the key): the board and the eraser on opposite sides of the
workspace centre line (which side is random), at random positions and headings, and the
board's height.

Contact bits: the felt collides with the table and the board, the board with the felt only,
the handle with the table and the pads/hand, the knob (and wipe_board_hidden's lip) with the
pads/hand only (a subset of what ``OBJECT_CONTACT_ATTRS`` would give: MJX evaluates 9 candidate
pairs, 12 with the lip, where the default bits on all four geoms would give 19).

The board is slippery: the felt/board contact is frictionless (condim 1 on both geoms; the
felt/table contact keeps MuJoCo's max rule, condim 3 with the table's friction 1, so the eraser
stands still on the table). With friction (0.15 to 0.6, condim 3) the light sprung felt
stick-slipped on the board at the rig's solver settings (5 ms, 5 Newton iterations): the
handle shook in the grip at tens of rad/s in MuJoCo C (which diverged at friction 0.15), and
in MJX it was once thrown out of the grip in 100 expert episodes. Without friction the press force reaches the hand only along the approach axis: the two
pads' tangential tactile forces sum to the press force minus the eraser's weight (0.78 N).

Clearing rule (``update_info``, once per control step): a marked cell accumulates one wipe
step when, at the end of that control step, (a) the felt/board normal force is inside
[``FORCE_LOW``, ``FORCE_HIGH``], (b) the felt's centre lies over the cell (board frame), and
(c) the felt moved at least ``MIN_SLIDE`` in the table plane since the previous control step
(wiping, not pressing in place). A cell with ``CLEAR_STEPS`` wipe steps is cleared (latched).
Pressing too lightly (below the band) or too hard (above it: the felt is near or past its
stop) does not count; pressing harder than ``SCRATCH_FORCE`` scratches the board (latched
``scratched``), which fails the episode.

Events (``info``): ``press_force`` the felt/board normal force (N); ``max_press_force``;
``wipe_steps`` f32[NUM_CELLS]; ``cleared`` bool[NUM_CELLS]; ``last_xy`` the felt centre at
the previous step; ``lifted`` latches once the eraser is ``LIFT_HEIGHT`` above the table;
``scratched``. Success = every cell cleared and not scratched. Progress = 0.1 * lifted +
0.9 * mean over cells of min(wipe_steps / CLEAR_STEPS, 1), and 0 once scratched.

The cameras see the wiping: ``physics`` fades each cell's colour from ``CELL_RGBA`` to the
board's (``BOARD_RGBA``) in proportion to its wipe steps, so a cleared cell is gone from the
image (before, every cell looked marked throughout and the cleared state was in ``info`` only).

``WipeBoard(hidden_physics=True)`` (the task ``wipe_board_hidden``) hides the felt's spring: each
episode's stiffness is drawn log-uniformly from ``HIDDEN_FELT_STIFFNESS`` (300 to 2400 N/m, 8x;
the preload stays 1 N), from its own stream of the reset key, so the scene and its look are
``wipe_board``'s for the same key, and the clearing band narrows to ``HIDDEN_FORCE_BAND``
[3.5, 6.5] N. The spring sits inside the eraser: no camera sees it until it is pressed, and
then only as a millimetre of travel (the band is 1.1 to 2.1 mm of compression on the stiffest
felt, 7 to 14 mm on the softest). A wipe at any one height holds the band on a stiffness
range of 2.4x at best (the band's ratio of spring forces), a third of the range in log terms:
the press force must be read while pressing, as the pads' shear carries it. ``info`` holds the
episode's ``felt_stiffness``; ``physics`` gives the MJX model fields that make the felt that
stiff (``RigEnv.episode_model``).

Two more changes make the force something only touch can set. The variant's actions add to the
commanded pose (``action_reference = "command"``, see ``mla_jax.sim.control``), so a held
downward step keeps loading the felt by its stiffness times the travel instead of settling at a
force the arm's stiffness sets. And its handle has a lip (``eraser_lip``, 2.5 mm proud of the
pinched faces, ``LIP_CLEARANCE`` under the pads' bottom edges at the grasp): without it the
handle slid up the grip under the press, at a speed the press force set (soft-contact creep, in
MuJoCo C 3 mm/s at 3 N and 7 mm/s at 6 N up the pinched handle), so any steady descent held one
force, whatever the felt, and a touch-blind press at 1.3 mm a step wiped 50 of 50 episodes. With
the lip the handle slides about 4.7 mm (from hanging on the knob) and then stops on the pads'
bottom edges, which carry the rest of the press: that contact is on the pads, so the touch
reading (their force along the fingertips) still includes it.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mla_jax.sim.scene import CameraSpec
from mla_jax.sim.task_api import BoundTask, TaskInit
from mla_jax.sim.tasks import _common

NUM_CELLS = 3
CELL_HALF = 0.02  # metres: 4 x 4 cm cells
CELL_PITCH = 0.05  # centre-to-centre along the board's x axis
CELL_CENTRES = tuple((k - (NUM_CELLS - 1) / 2) * CELL_PITCH for k in range(NUM_CELLS))  # board-frame x
BOARD_HALF = (0.09, 0.035, 0.0125)
BOARD_TOP_Z = (0.004, 0.024)  # height of the board's top face above the table (its lower part is sunk in the table)
BOARD_DAMPING = 1e5  # N s/m on the board's joints (with gravity compensated): it creeps < 0.1 mm/s under a 10 N push

FORCE_LOW = 3.0  # newtons between the felt and the board: the clearing band
FORCE_HIGH = 8.0
SCRATCH_FORCE = 25.0  # above this the board is scratched (failure)
CLEAR_STEPS = 3  # control steps of in-band sliding over a cell
MIN_SLIDE = 0.002  # metres the felt must slide per control step to count as wiping
LIFT_HEIGHT = 0.03

FELT_HALF = (0.03, 0.018, 0.01)
FELT_MASS = 0.04
FELT_STIFFNESS = 600.0  # N/m
FELT_PRELOAD = 1.0  # N at rest (the spring holds the felt against its lower stop)
FELT_TRAVEL = 0.014  # metres of compression before the felt bottoms out (less than its thickness)
FELT_DAMPING = 6.0  # N s/m
HANDLE_HALF = (0.022, 0.012, 0.022)  # pinched across its x extent
KNOB_HALF = (0.03, 0.012, 0.006)
HANDLE_Z = 2 * FELT_HALF[2] + HANDLE_HALF[2]  # handle centre above the eraser origin
KNOB_Z = HANDLE_Z + HANDLE_HALF[2] + KNOB_HALF[2]
GRASP_HEIGHT = HANDLE_Z + HANDLE_HALF[2] - 0.013  # tcp height above the origin (pad tops 3 mm under the knob)
# wipe_board_hidden's handle has a lip under the pads (see the module docstring): its top face
# LIP_CLEARANCE under the pads' bottom edges at the grasp, overhanging the handle's pinched faces
# by LIP_HALF[0] - HANDLE_HALF[0] (the pads are 4 mm thick)
PAD_HALF_HEIGHT = 0.01  # the rig's pads (mla_jax.sim.scene): 2 cm tall, centred on the tcp
LIP_CLEARANCE = 0.0015
LIP_HALF = (HANDLE_HALF[0] + 0.0025, HANDLE_HALF[1], 0.003)
LIP_Z = GRASP_HEIGHT - PAD_HALF_HEIGHT - LIP_CLEARANCE - LIP_HALF[2]

# wipe_board_hidden (see the module docstring)
HIDDEN_FELT_STIFFNESS = (300.0, 2400.0)  # N/m, log-uniform per episode
HIDDEN_FORCE_BAND = (3.5, 6.5)  # newtons: the clearing band of the hidden-stiffness variant
HIDDEN_STREAM = 1  # jax.random.fold_in(key, HIDDEN_STREAM) draws the stiffness

BOARD_X = (0.44, 0.54)
BOARD_SIDE_Y = (0.09, 0.15)  # |y| of the board centre
BOARD_MAX_YAW = 0.5
ERASER_X = (0.42, 0.55)
ERASER_SIDE_Y = (0.07, 0.15)
ERASER_MAX_YAW = 0.4



BOARD_RGBA = (0.95, 0.95, 0.95, 1.0)
CELL_RGBA = (0.15, 0.15, 0.15, 1.0)  # the marks, at their first wipe step


def _box(name, half, pos, rgba, extra):
    f = lambda v: " ".join(f"{float(x):.6g}" for x in v)
    return f'<geom name="{name}" type="box" size="{f(half)}" pos="{f(pos)}" rgba="{f(rgba)}" {extra}/>'


def _fragment(lip: bool = False) -> str:
    visual = 'contype="0" conaffinity="0" mass="0"'
    handle = _box(
        "eraser_handle", HANDLE_HALF, (0, 0, HANDLE_Z), (0.2, 0.35, 0.75, 1),
        'contype="2" conaffinity="5" condim="3" friction="2 0.005 0.0001" mass="0.03"',  # a rubbery grip
    )
    knob = _box(
        "eraser_knob", KNOB_HALF, (0, 0, KNOB_Z), (0.2, 0.35, 0.75, 1),
        'contype="2" conaffinity="4" condim="3" mass="0.01"',
    )
    if lip:  # touches the pads (and the hand) only, as the knob does
        knob += _box("eraser_lip", LIP_HALF, (0, 0, LIP_Z), (0.2, 0.35, 0.75, 1),
                     'contype="2" conaffinity="4" condim="3" mass="0.005"')
    felt = _box(
        "eraser_felt", FELT_HALF, (0, 0, FELT_HALF[2]), (0.25, 0.25, 0.25, 1),
        f'contype="2" conaffinity="9" condim="1" mass="{FELT_MASS}"',  # condim: see the module docstring
    )
    springref = -FELT_PRELOAD / FELT_STIFFNESS
    # The board's body origin is the centre of its top face; it collides with the felt only.
    board = _box("board_surface", BOARD_HALF, (0, 0, -BOARD_HALF[2]), BOARD_RGBA, 'contype="8" conaffinity="0" condim="1"')
    cells = "".join(
        _box(f"board_cell{k}", (CELL_HALF, CELL_HALF, 0.0003), (c, 0, 0.0003), CELL_RGBA, visual)
        for k, c in enumerate(CELL_CENTRES)
    )
    return f"""
    <body name="eraser" pos="0.5 -0.1 0"><freejoint name="eraser_free"/>
      {handle}{knob}
      <body name="eraser_felt" pos="0 0 0">
        <joint name="eraser_spring" type="slide" axis="0 0 1" range="0 {FELT_TRAVEL}" stiffness="{FELT_STIFFNESS}"
               springref="{springref:.6g}" damping="{FELT_DAMPING}" armature="0.001"
               solreflimit="0.01 1" solimplimit="0.95 0.99 0.001"/>
        {felt}
      </body>
    </body>
    <body name="board" pos="0 0 0" gravcomp="1">
      <inertial pos="0 0 0" mass="1" diaginertia="1e-2 1e-2 1e-2"/>
      <joint name="board_x" type="slide" axis="1 0 0" damping="{BOARD_DAMPING:g}" armature="1"/>
      <joint name="board_y" type="slide" axis="0 1 0" damping="{BOARD_DAMPING:g}" armature="1"/>
      <joint name="board_z" type="slide" axis="0 0 1" damping="{BOARD_DAMPING:g}" armature="1"/>
      <joint name="board_yaw" type="hinge" axis="0 0 1" damping="{BOARD_DAMPING:g}" armature="0.1"/>
      {board}{cells}
    </body>"""


# Main camera (see ``mla_jax.sim.tasks``): elevation 45 deg, azimuth 60 deg, 1.3 m from a point 0.1 m
# over the table, fitted so the objects and the low gripper fill the 64 x 64 image.
CAMERA = CameraSpec("front", pos=(0.995, 0.796, 1.019), lookat=(0.535, 0, 0.1), fovy=24.5)


class WipeBoard(BoundTask):
    name = "wipe_board"
    num_arms = 1
    instruction = "wipe the marked cells off the board with the eraser"
    episode_length = 90  # the expert is done by step 75 (100 keys), first success by step 68
    camera = CAMERA

    force_band = (FORCE_LOW, FORCE_HIGH)

    def __init__(self, hidden_physics: bool = False):
        self.objects = _fragment(lip=hidden_physics)
        self.hidden_physics = hidden_physics
        if hidden_physics:
            self.name = "wipe_board_hidden"
            self.action_reference = "command"  # a held step keeps loading the felt (mla_jax.sim.control)
            self.force_band = HIDDEN_FORCE_BAND
            self.episode_length = 110  # a soft felt takes more press steps

    def lookup(self, model, scene) -> dict:
        """The ids this task reads (static ints); ``bind`` stores them as ``ids``."""
        b = scene.object_body_ids
        jadr = lambda n: int(model.jnt_qposadr[model.joint(n).id])
        return dict(
            eraser=b["eraser"],
            board=b["board"],
            felt_body=int(model.body("eraser_felt").id),
            eraser_adr=_common.free_joint_qpos_adr(model, b["eraser"]),
            spring_adr=jadr("eraser_spring"),
            spring=_common.SpringJoint.of(model, "eraser_spring", b["eraser"]),
            board_adr=(jadr("board_x"), jadr("board_y"), jadr("board_z"), jadr("board_yaw")),
            felt=int(model.geom("eraser_felt").id),
            board_surface=int(model.geom("board_surface").id),
            cells=np.array([int(model.geom(f"board_cell{k}").id) for k in range(NUM_CELLS)], np.int32),
        )

    def init(self, key, model, scene) -> TaskInit:
        ids = self.ids
        k_side, k_b, k_e, k_yb, k_ye, k_zb = jax.random.split(key, 6)
        side = jnp.where(jax.random.bernoulli(k_side), 1.0, -1.0)
        b = _common.uniform(k_b, (BOARD_X[0], BOARD_SIDE_Y[0]), (BOARD_X[1], BOARD_SIDE_Y[1]))
        e = _common.uniform(k_e, (ERASER_X[0], ERASER_SIDE_Y[0]), (ERASER_X[1], ERASER_SIDE_Y[1]))
        board_yaw = jax.random.uniform(k_yb, (), minval=-BOARD_MAX_YAW, maxval=BOARD_MAX_YAW)
        eraser_pos = jnp.array([e[0], -side * e[1], 0.0])
        qpos = jnp.asarray(scene.home_qpos, jnp.float32)
        qpos = _common.place_free_body(
            qpos, ids["eraser_adr"], eraser_pos, jax.random.uniform(k_ye, (), minval=-ERASER_MAX_YAW, maxval=ERASER_MAX_YAW)
        )
        bx, by, bz, byaw = ids["board_adr"]
        top = jax.random.uniform(k_zb, (), minval=BOARD_TOP_Z[0], maxval=BOARD_TOP_Z[1])
        qpos = qpos.at[bx].set(b[0]).at[by].set(side * b[1]).at[bz].set(top).at[byaw].set(board_yaw)
        qpos = qpos.at[ids["spring_adr"]].set(0.0)
        info = {
            "press_force": jnp.zeros((), jnp.float32),
            "max_press_force": jnp.zeros((), jnp.float32),
            "wipe_steps": jnp.zeros((NUM_CELLS,), jnp.float32),
            "cleared": jnp.zeros((NUM_CELLS,), bool),
            "last_xy": eraser_pos[:2].astype(jnp.float32),
            "lifted": jnp.zeros((), bool),
            "scratched": jnp.zeros((), bool),
        }
        if self.hidden_physics:
            info["felt_stiffness"] = _common.log_uniform(jax.random.fold_in(key, HIDDEN_STREAM), *HIDDEN_FELT_STIFFNESS)
        return TaskInit(qpos=qpos, qvel=jnp.zeros((model.nv,), jnp.float32), info=info)

    def physics(self, model, info) -> dict:
        """The cells' colours, faded by their wipe steps (``geom_rgba``), and on
        ``wipe_board_hidden`` the episode's felt spring (``_common.SpringJoint.fields``: its
        stiffness, the same preload)."""
        wiped = jnp.clip(info["wipe_steps"] / CLEAR_STEPS, 0.0, 1.0)[:, None]
        rgb = (1.0 - wiped) * jnp.asarray(CELL_RGBA[:3]) + wiped * jnp.asarray(BOARD_RGBA[:3])
        fields = {"geom_rgba": jnp.asarray(model.geom_rgba).at[self.ids["cells"], :3].set(rgb)}
        if self.hidden_physics:
            fields.update(self.ids["spring"].fields(model, info["felt_stiffness"], FELT_PRELOAD))
        return fields

    # ---------------------------------------------------------------------------------
    def board_frame(self, data):
        """Board top-face centre xy f32[2] and heading f32[] (the row of cells runs along the heading)."""
        ids = self.ids
        return data.xpos[ids["board"], :2], _common.body_yaw(data, ids["board"])

    def board_top(self, data):
        """Height of the board's top face. -> f32[]"""
        return data.xpos[self.ids["board"], 2]

    def cell_centres_world(self, data):
        """World xy of every cell centre. -> f32[NUM_CELLS, 2]"""
        centre, yaw = self.board_frame(data)
        axis = jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])
        return centre[None] + jnp.asarray(CELL_CENTRES, jnp.float32)[:, None] * axis[None]

    def felt_xy(self, data):
        """World xy of the felt's centre. -> f32[2]"""
        return data.xpos[self.ids["felt_body"], :2]

    def clear_rule(self, info, force, felt_xy, centre, yaw):
        """The clearing rule on explicit quantities (see the module docstring); -> new info.

        force: f32[] felt/board normal force; felt_xy: f32[2]; centre, yaw: the board's pose.
        """
        rel = felt_xy - centre
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        u = c * rel[0] + s * rel[1]  # board frame
        v = -s * rel[0] + c * rel[1]
        over = (jnp.abs(u - jnp.asarray(CELL_CENTRES, jnp.float32)) <= CELL_HALF) & (jnp.abs(v) <= CELL_HALF)
        low, high = self.force_band
        in_band = (force >= low) & (force <= high)
        slid = jnp.linalg.norm(felt_xy - info["last_xy"]) >= MIN_SLIDE
        wiped = over & in_band & slid
        steps = info["wipe_steps"] + wiped.astype(jnp.float32)
        return dict(
            info,
            press_force=force,
            max_press_force=jnp.maximum(info["max_press_force"], force),
            wipe_steps=steps,
            cleared=info["cleared"] | (steps >= CLEAR_STEPS),
            last_xy=felt_xy.astype(jnp.float32),
            scratched=info["scratched"] | (force > SCRATCH_FORCE),
        )

    def update_info(self, info, data, tactile):
        del tactile
        ids = self.ids
        force = _common.contact_normal_force(data, [ids["felt"]], [ids["board_surface"]])
        centre, yaw = self.board_frame(data)
        new = self.clear_rule(info, force, self.felt_xy(data), centre, yaw)
        new["lifted"] = info["lifted"] | (data.xpos[ids["eraser"], 2] > LIFT_HEIGHT)
        return new

    def success(self, info, data):
        del data
        return jnp.all(info["cleared"]) & ~info["scratched"]

    def progress(self, info, data):
        del data
        wiped = jnp.mean(jnp.clip(info["wipe_steps"] / CLEAR_STEPS, 0.0, 1.0))
        p = 0.1 * info["lifted"].astype(jnp.float32) + 0.9 * wiped
        return jnp.where(info["scratched"], 0.0, p)
