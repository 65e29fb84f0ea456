"""Lift a fragile object: grasp it gently enough not to crush it and lift it off the table.

Scene: one fragile box (4 x 4 x 6 cm, 80 g) at a random position and heading.

Events (``info``): ``grip_force`` is the larger of the two pads' tactile normal forces (N);
``broken`` latches once it exceeds ``BREAK_FORCE`` (a full-strength grip does); ``lifted``
latches once the object's centre is ``LIFT_HEIGHT`` above its resting height. Success =
lifted and not broken (on ``lift_fragile_hidden``: and still held at least half that high).

``LiftFragile(hidden_physics=True)`` (the task ``lift_fragile_hidden``) hides how strong and how
heavy the box is. Its +x wall (the face one pad closes on) is a plate on a slide joint held
against a stop by a preloaded spring: the preload is the box's crush strength ``crush_force``,
drawn log-uniformly from ``HIDDEN_CRUSH_FORCE`` per episode; the plate stays on its stop while
the pads press under it and gives way (a soft spring past the stop) once they press harder. The
box is crushed (``broken``) once the plate has given ``CRUSH_TRAVEL``. Its mass is tied to its
strength (``MASS_PER_NEWTON``: a sturdier box is heavier), so a weak box needs a light grip and a
strong one a firm grip: the grips that hold it without crushing it lie between a fraction of its
strength (the pads' soft friction lets a box creep down the grip once its weight passes about a
fifth of the grip's two pad forces, and drops it) and its strength, a band that moves with the
draw at both ends, which no one grip covers over the range. The cameras see a box of the
nominal size and colour; what tells a strong box from a weak one is the force at which the pads
feel the wall give. ``info`` holds ``crush_force``, ``mass`` and the plate's travel
``wall_travel``; ``physics`` gives the MJX model fields (the spring's preload, the box's mass and
inertia).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mla_jax.sim.scene import CameraSpec, GeomSpec, ObjectSpec
from mla_jax.sim.task_api import BoundTask, TaskInit
from mla_jax.sim.tasks import _common

BREAK_FORCE = 7.0  # newtons on either pad
LIFT_HEIGHT = 0.08  # metres
OBJECT_HALF = (0.02, 0.02, 0.03)
OBJECT_X = (0.42, 0.56)
OBJECT_Y = (-0.15, 0.15)
MAX_YAW = 0.5

# lift_fragile_hidden (see the module docstring)
HIDDEN_CRUSH_FORCE = (1.2, 6.0)  # newtons of pad force at which the wall gives, log-uniform per episode
MASS_PER_NEWTON = 0.019  # kg of box per newton of crush strength (28-119 g with the wall)
CRUSH_TRAVEL = 0.001  # metres the wall may give before the box is crushed
WALL_HALF = (0.0015, OBJECT_HALF[1], OBJECT_HALF[2] - 0.002)  # the sprung plate on the +x face
WALL_MASS = 0.005
WALL_STIFFNESS = 100.0  # N/m past the stop: the wall gives softly once it yields
# The plate's dof inertia: the joint limit's stop is a soft constraint whose stiffness scales with
# the effective mass (about 1e4 N/m per kg at the rig's 5 ms step), so a bare 5 g plate would sink
# centimetres into its stop; at 0.5 kg the stop holds within 0.3 mm up to the preload.
WALL_ARMATURE = 0.5
HIDDEN_STREAM = 1  # jax.random.fold_in(key, HIDDEN_STREAM) draws the crush strength


BOX_RGBA = (0.95, 0.85, 0.55, 1)


def _sprung_wall_fragment() -> str:
    """lift_fragile_hidden's box as MJCF: the nominal box's shape and colour, its +x face a plate on
    a preloaded slide joint (moving inwards, a stop at rest; ``physics`` sets each episode's
    preload and mass; the compiled ones are the range's geometric mean)."""
    f = lambda v: " ".join(f"{float(x):.6g}" for x in v)
    nominal = float(np.sqrt(HIDDEN_CRUSH_FORCE[0] * HIDDEN_CRUSH_FORCE[1]))
    core_half = (OBJECT_HALF[0] - WALL_HALF[0], OBJECT_HALF[1], OBJECT_HALF[2])
    damping = 2.0 * np.sqrt(WALL_STIFFNESS * WALL_ARMATURE)  # critical, on the armature
    friction = 'friction="1.5 0.005 0.0001"'  # the nominal box's
    return f"""
    <body name="fragile" pos="0.5 0 {OBJECT_HALF[2]:.6g}"><freejoint name="fragile_free"/>
      <geom name="fragile_box" type="box" size="{f(core_half)}" pos="{-WALL_HALF[0]:.6g} 0 0" rgba="{f(BOX_RGBA)}"
            contype="2" conaffinity="7" condim="3" {friction} mass="{MASS_PER_NEWTON * nominal:.6g}"/>
      <body name="fragile_wall" pos="{OBJECT_HALF[0] - WALL_HALF[0]:.6g} 0 0">
        <joint name="fragile_wall" type="slide" axis="-1 0 0" range="0 0.01" stiffness="{WALL_STIFFNESS:g}"
               springref="{-nominal / WALL_STIFFNESS:.6g}" damping="{damping:.6g}" armature="{WALL_ARMATURE:g}"/>
        <geom name="fragile_wall" type="box" size="{f(WALL_HALF)}" rgba="{f(BOX_RGBA)}" contype="2" conaffinity="4"
              condim="3" {friction} mass="{WALL_MASS:g}"/>
      </body>
    </body>"""


# Main camera (see ``mla_jax.sim.tasks``): elevation 45 deg, azimuth 60 deg, 1.3 m from a point 0.1 m
# over the table, fitted so the objects and the low gripper fill the 64 x 64 image.
CAMERA = CameraSpec("front", pos=(0.95, 0.791, 1.019), lookat=(0.49, -0.005, 0.1), fovy=20.8)


class LiftFragile(BoundTask):
    name = "lift_fragile"
    num_arms = 1
    instruction = "gently lift the fragile box"
    episode_length = 80
    camera = CAMERA

    def __init__(self, hidden_physics: bool = False):
        self.hidden_physics = hidden_physics
        if hidden_physics:
            self.name = "lift_fragile_hidden"
            self.episode_length = 120  # a strong box takes more squeeze steps
            self.objects = _sprung_wall_fragment()
        else:
            self.objects = (
                ObjectSpec(
                    "fragile",
                    (GeomSpec("box", OBJECT_HALF, rgba=BOX_RGBA, mass=0.08, friction=(1.5, 0.005, 0.0001),
                              name="fragile_box"),),
                    pos=(0.5, 0.0, OBJECT_HALF[2]),
                ),
            )

    def lookup(self, model, scene) -> dict:
        b = scene.object_body_ids["fragile"]
        ids = dict(body=b, adr=_common.free_joint_qpos_adr(model, b))
        if self.hidden_physics:
            ids["wall"] = _common.SpringJoint.of(model, "fragile_wall", b)
            ids["core_mass"] = float(model.body_mass[b])
            ids["core_inertia"] = np.asarray(model.body_inertia[b], np.float32)
        return ids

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
        if self.hidden_physics:
            crush = _common.log_uniform(jax.random.fold_in(key, HIDDEN_STREAM), *HIDDEN_CRUSH_FORCE)
            info.update(crush_force=crush, mass=WALL_MASS + MASS_PER_NEWTON * crush,
                        wall_travel=jnp.zeros((), jnp.float32))
        return TaskInit(qpos=qpos, qvel=jnp.zeros((model.nv,), jnp.float32), info=info)

    def physics(self, model, info) -> dict:
        """lift_fragile_hidden's per-episode box: the wall spring's preload (its crush strength, at
        the compiled stiffness) and the box's mass, the core's inertia scaled with it."""
        if not self.hidden_physics:
            return {}
        ids = self.ids
        fields = ids["wall"].fields(model, jnp.asarray(WALL_STIFFNESS, jnp.float32), info["crush_force"])
        fields.pop("dof_armature"), fields.pop("dof_damping")  # the stiffness is the compiled one: unchanged
        core = info["mass"] - WALL_MASS
        scale = core / ids["core_mass"]
        fields["body_mass"] = jnp.asarray(model.body_mass).at[ids["body"]].set(core)
        fields["body_inertia"] = jnp.asarray(model.body_inertia).at[ids["body"]].set(
            jnp.asarray(ids["core_inertia"]) * scale)
        return fields

    def update_info(self, info, data, tactile):
        grip = jnp.maximum(tactile[0, 0], tactile[0, 6])
        lifted = info["lifted"] | (data.xpos[self.ids["body"], 2] > OBJECT_HALF[2] + LIFT_HEIGHT)
        new = dict(info, grip_force=grip, max_grip_force=jnp.maximum(info["max_grip_force"], grip), lifted=lifted)
        if self.hidden_physics:
            travel = data.qpos[self.ids["wall"].qpos_adr]
            new["wall_travel"] = travel
            new["broken"] = info["broken"] | (travel > CRUSH_TRAVEL)
        else:
            new["broken"] = info["broken"] | (grip > BREAK_FORCE)
        return new

    def success(self, info, data):
        ok = info["lifted"] & ~info["broken"]
        if self.hidden_physics:  # and still held up: a grip too light for a heavy box drops it after the lift
            ok = ok & (data.xpos[self.ids["body"], 2] > OBJECT_HALF[2] + 0.5 * LIFT_HEIGHT)
        return ok

    def progress(self, info, data):
        height = data.xpos[self.ids["body"], 2] - OBJECT_HALF[2]
        raised = jnp.clip(height / LIFT_HEIGHT, 0.0, 1.0)
        return jnp.where(info["broken"], 0.0, jnp.maximum(raised, info["lifted"].astype(jnp.float32)))
