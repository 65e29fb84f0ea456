"""Press a stamp onto a sheet of paper: pick the stamp, press until the contact force passes a
threshold, then lift it off.

Scene: a stamp (a 5 x 5 x 2 cm base with a 3.6 x 4 x 5 cm box handle, pinched across its 3.6 cm, under a
4.2 cm knob; its body origin is at the centre of its printing face) and a free 10 x 10 cm sheet of paper, on opposite sides of
the workspace centre line (which side is random), both at random positions and headings.

Events (``info``): ``press_force`` is the current stamp-face/paper normal force (N);
``pressed`` latches once it passes ``PRESS_THRESHOLD``; ``lifted`` latches once the stamp is
carried ``LIFT_HEIGHT`` above the table; ``done`` latches once the stamp is ``LIFT_HEIGHT``
above the paper after a press. Success = ``done`` (the press event is required).

``PressStamp(hidden_physics=True)`` (the task ``press_stamp_hidden``) makes it a self-inking
stamp: its face (body ``stamp_face_body``) rides on a preloaded spring inside the handle (slide
joint ``stamp_spring``, ``SPRING_PRELOAD`` at rest, ``SPRING_TRAVEL`` of compression before it
bottoms out on a stiff stop) whose stiffness each episode draws log-uniformly from
``HIDDEN_SPRING_STIFFNESS`` (250 to 2000 N/m, 8x; its own stream of the reset key, so the poses
and the look per key are ``press_stamp``'s). The press must pass ``HIDDEN_PRESS_BAND[0]`` (4 N)
and stay under ``HIDDEN_PRESS_BAND[1]`` (8 N): above it the print smudges (``smudged``
latches, the episode fails). The threshold is 1.3 mm of compression on the stiffest spring and
10 mm on the softest, the smudge limit 3.3 mm and past the stop: a press to any one depth lands
inside the band on a stiffness range of 2.5x at best, under half of the range in log terms. The
spring is inside the stamp (no camera sees it); the pads' shear carries the press force. The
band is half the nominal task's threshold because the handle is held by friction, which the
rig's soft contacts let creep under a sustained load (~5 mm/s at 7 N): a slow, force-following
press at 8-16 N slid the handle up the grip until the knob met the palm, whose contact the pads
do not feel. ``info`` holds the episode's ``spring_stiffness``; ``physics`` gives the MJX model
fields that make the spring that stiff (``RigEnv.episode_model``).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from mla_jax.sim.scene import CameraSpec, GeomSpec, ObjectSpec, geom_xml
from mla_jax.sim.task_api import BoundTask, TaskInit
from mla_jax.sim.tasks import _common

PRESS_THRESHOLD = 8.0  # newtons between the stamp face and the paper
LIFT_HEIGHT = 0.03  # metres
STAMP_BASE_HALF = (0.025, 0.025, 0.01)
# The handle is sized for a grasp as forgiving as lift_fragile's box: the open pads clear the knob by
# 21 mm a side, and the handle's 4 cm depth is over twice the pads' 1.8 cm width. The first stamp (a 4.4 x 2.4 cm handle under a 6 cm knob)
# let the expert's grasp miss by at most 8 mm across and 6 mm along the pinch, half lift_fragile's
# margins, and the policies trained on it mostly never lifted it. A 4.8 cm knob (6 mm of overhang a
# side) still failed 16 mm across 7 / 8 times (``bench/bench_grasp_tolerance.py``): a pad landing on
# the overhang tipped the stamp; with 3 mm of overhang the grasp holds 16 mm across 7 / 8 times.
STAMP_HANDLE_HALF = (0.018, 0.02, 0.025)  # pinched across its x extent
STAMP_CAP_HALF = (0.021, 0.02, 0.006)  # a knob on the handle: it rests on the pads, so a held stamp cannot slide down
GRASP_HEIGHT = 0.057  # handle point the fingers close on (pad tops 3 mm under the knob), above the stamp face
PAPER_HALF = (0.05, 0.05, 0.001)
STAMP_X = (0.42, 0.55)
PAPER_X = (0.42, 0.56)
SIDE_Y = (0.06, 0.15)  # |y| of either object
MAX_YAW = 0.4

# press_stamp_hidden (see the module docstring)
HIDDEN_SPRING_STIFFNESS = (250.0, 2000.0)  # N/m, log-uniform per episode
HIDDEN_PRESS_BAND = (4.0, 8.0)  # newtons: the press threshold and the smudge limit
SPRING_PRELOAD = 1.0  # N at rest (the spring holds the face against its lower stop)
SPRING_TRAVEL = 0.016  # metres of compression before the face bottoms out (less than its thickness)
# The compiled spring (every episode sets its own stiffness, growing the dof's inertia above this
# one so that the natural frequency stays this one's, ~170 rad/s, which the rig's 5 ms step
# integrates: _common.SpringJoint), and its damping
SPRING_COMPILED_STIFFNESS = 600.0  # N/m
SPRING_DAMPING = 6.0  # N s/m
HIDDEN_STREAM = 1  # jax.random.fold_in(key, HIDDEN_STREAM) draws the stiffness


# Main camera (see ``mla_jax.sim.tasks``): elevation 45 deg, azimuth 60 deg, 1.3 m from a point 0.1 m
# over the table, fitted so the objects and the low gripper fill the 64 x 64 image.
CAMERA = CameraSpec("front", pos=(0.955, 0.816, 1.019), lookat=(0.495, 0.02, 0.1), fovy=22.6)


class PressStamp(BoundTask):
    name = "press_stamp"
    num_arms = 1
    instruction = "press the stamp onto the paper"
    episode_length = 110
    camera = CAMERA
    press_threshold = PRESS_THRESHOLD
    # No contact cap (``Task.max_contact_points``): the 24 deepest of its 68 candidate contacts cover
    # the most its expert touches at once (22) and make a control step 1.4x cheaper, but under that
    # cap one expert episode of the keyframe fixture's four (key 1001) fails when the batch runs on
    # one device and succeeds on two: the cap's choice among near-equal contacts is not stable.

    def __init__(self, hidden_physics: bool = False):
        self.hidden_physics = hidden_physics
        if hidden_physics:
            self.name = "press_stamp_hidden"
            self.press_threshold, self.smudge_force = HIDDEN_PRESS_BAND
            self.episode_length = 130  # a soft spring takes more press steps
            # actions add to the commanded pose: with deltas on the measured pose a held 1-1.5 mm
            # step loads any of these springs to 4-8 N through the arm's give, and a touch-blind
            # press by command succeeded 97 / 100 (mla_jax.sim.control)
            self.action_reference = "command"
            self.objects = _sprung_fragment(self._object_specs())
        else:
            self.objects = self._object_specs()

    @staticmethod
    def _object_specs():
        base_z = STAMP_BASE_HALF[2]
        handle_z = 2 * STAMP_BASE_HALF[2] + STAMP_HANDLE_HALF[2]
        cap_z = handle_z + STAMP_HANDLE_HALF[2] + STAMP_CAP_HALF[2]
        return (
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
        spring = {"spring": _common.SpringJoint.of(model, "stamp_spring", b["stamp"])} if self.hidden_physics else {}
        return dict(
            **spring,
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
        if self.hidden_physics:
            info["smudged"] = jnp.zeros((), bool)
            info["spring_stiffness"] = _common.log_uniform(jax.random.fold_in(key, HIDDEN_STREAM),
                                                           *HIDDEN_SPRING_STIFFNESS)
        return TaskInit(qpos=qpos, qvel=jnp.zeros((model.nv,), jnp.float32), info=info)

    def physics(self, model, info) -> dict:
        """The episode's face spring in the MJX model (``_common.SpringJoint.fields``: its
        stiffness, the same preload); none for the nominal task."""
        if not self.hidden_physics:
            return {}
        return self.ids["spring"].fields(model, info["spring_stiffness"], SPRING_PRELOAD)

    def update_info(self, info, data, tactile):
        del tactile
        ids = self.ids
        force = _common.contact_normal_force(data, [ids["face"]], [ids["sheet"]])
        pressed = info["pressed"] | (force > self.press_threshold)
        stamp_z = data.xpos[ids["stamp"], 2]
        paper_top = data.xpos[ids["paper"], 2] + PAPER_HALF[2]
        lifted = info["lifted"] | (stamp_z > LIFT_HEIGHT)
        done = info["done"] | (pressed & (stamp_z > paper_top + LIFT_HEIGHT))
        new = {
            "press_force": force,
            "max_press_force": jnp.maximum(info["max_press_force"], force),
            "pressed": pressed,
            "lifted": lifted,
            "done": done,
        }
        if self.hidden_physics:
            new["smudged"] = info["smudged"] | (force > self.smudge_force)
            new["spring_stiffness"] = info["spring_stiffness"]
        return new

    def success(self, info, data):
        del data
        return info["done"] & ~info["smudged"] if self.hidden_physics else info["done"]

    def progress(self, info, data):
        del data
        press = jnp.clip(info["max_press_force"] / self.press_threshold, 0.0, 1.0)
        p = 0.25 * info["lifted"] + 0.5 * press + 0.25 * info["done"]
        return jnp.where(info["smudged"], 0.0, p) if self.hidden_physics else p


def _sprung_fragment(specs) -> str:
    """press_stamp_hidden's objects as MJCF: the nominal stamp's handle and knob on its free body,
    its face on a child body sliding up into the handle against the spring (a preloaded joint
    with a stiff stop at ``SPRING_TRAVEL``; the episode's stiffness comes from ``physics``), and
    the nominal paper. Geometry, masses, colours and contact bits are the nominal objects'."""
    f = lambda v: " ".join(f"{float(x):.6g}" for x in v)
    stamp, paper = specs
    geom = lambda g: geom_xml(g, g.name)
    face, handle, knob = stamp.geoms
    nominal = SPRING_COMPILED_STIFFNESS
    return f"""
    <body name="stamp" pos="{f(stamp.pos)}"><freejoint name="stamp_free"/>
      {geom(handle)}{geom(knob)}
      <body name="stamp_face_body" pos="0 0 0">
        <joint name="stamp_spring" type="slide" axis="0 0 1" range="0 {SPRING_TRAVEL}" stiffness="{nominal}"
               springref="{-SPRING_PRELOAD / nominal:.6g}" damping="{SPRING_DAMPING}" armature="0.001"
               solreflimit="0.01 1" solimplimit="0.95 0.99 0.001"/>
        {geom(face)}
      </body>
    </body>
    <body name="paper" pos="{f(paper.pos)}"><freejoint name="paper_free"/>{geom(paper.geoms[0])}</body>"""
