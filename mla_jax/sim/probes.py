"""Generalization probes: a task's episodes with something the demonstrations never showed.

``probe_task(task, probe)`` wraps a task so that each episode keeps the base task's initial
condition, instruction, success rule and scripted expert, and changes one thing, drawn from its
own stream of the reset key (``jax.random.fold_in(key, PROBE_STREAM)``), so that probe and
nominal episodes on the same keys pair up:

* ``colour``: every geom of the task's objects takes a colour from ``UNSEEN_COLOURS`` (saturated
  greens, purples, cyans, oranges: none of the rig's object, table or gripper colours), a
  random one per geom. Only the look changes: depth, point cloud and physics are the base's.
* ``size``: the grasped geom (``SIZE_GEOMS``) is scaled across its horizontal extents by a factor
  from ``UNSEEN_SCALES`` (0.75-0.88 or 1.12-1.25: 3.0-3.5 or 4.5-5.0 cm for the 4 cm fragile box,
  within the gripper's 8 cm opening), its height and mass kept, so its resting pose is the base's.
* ``distractor``: an extra free box (``DISTRACTOR``, 3 x 3 x 4 cm, 60 g, teal) that no
  demonstration had, on the table among the task's objects, at least ``DISTRACTOR_CLEARANCE``
  from each object's footprint and inside the region the task's camera was fitted to
  (``DISTRACTOR_REGION``). The scene's model gains a body: its privileged ``object_pose`` grows
  by 7 values (the perception policies do not read it).

The per-episode look and size ride in ``info`` and reach the model through the task's
``physics`` hook (``RigEnv.episode_model``), which the renderer reads too.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mla_jax.errors import UnknownNameError
from mla_jax.sim.scene import GeomSpec, ObjectSpec, object_xml
from mla_jax.sim.task_api import BoundTask, TaskInit
from mla_jax.sim.tasks import _common

PROBES = ("colour", "size", "distractor")
PROBE_STREAM = 2  # fold_in(key, 1) is the hidden-physics stream of the *_hidden tasks

UNSEEN_COLOURS = np.array([
    (0.20, 0.70, 0.25),  # green
    (0.55, 0.25, 0.80),  # purple
    (0.10, 0.75, 0.75),  # cyan
    (1.00, 0.50, 0.05),  # orange
    (0.85, 0.30, 0.60),  # pink
    (0.60, 0.75, 0.10),  # lime
], np.float32)
UNSEEN_SCALES = ((0.75, 0.88), (1.12, 1.25))  # horizontal scale factors, either band, uniform
# the geom each task's expert (and policy) grasps: scaled across its x and y half-extents
SIZE_GEOMS = {
    "lift_fragile": "fragile_box",
    "press_stamp": "stamp_handle",
    "press_stamp_hidden": "stamp_handle",
}
DISTRACTOR_HALF = (0.015, 0.015, 0.02)
DISTRACTOR = ObjectSpec(
    "distractor",
    (GeomSpec("box", DISTRACTOR_HALF, rgba=(0.10, 0.55, 0.55, 1), mass=0.06, name="distractor_box"),),
    pos=(0.3, 0.0, DISTRACTOR_HALF[2]),
)
# (x, y) low and high corners: the task's object sampling region, which its camera keeps in view
DISTRACTOR_REGION = {
    "lift_fragile": ((0.42, -0.15), (0.56, 0.15)),
    "press_stamp": ((0.42, -0.15), (0.56, 0.15)),
    "press_stamp_hidden": ((0.42, -0.15), (0.56, 0.15)),
}
DISTRACTOR_CLEARANCE = 0.02  # metres between the distractor's and an object's bounding circles
DISTRACTOR_CANDIDATES = 64


def probe_task(task, probe: str):
    """``task`` with probe ``probe`` (one of ``PROBES``) applied to every episode."""
    if probe not in PROBES:
        raise UnknownNameError(f"unknown probe {probe!r}; valid probes: {', '.join(PROBES)}")
    table = {"size": SIZE_GEOMS, "distractor": DISTRACTOR_REGION}.get(probe)
    if table is not None and task.name not in table:
        raise UnknownNameError(f"probe {probe!r} is defined for the tasks {', '.join(table)}, not {task.name!r}")
    return ProbedTask(task, probe)


def sample_scale(key: jax.Array) -> jax.Array:
    """A horizontal scale factor from either band of ``UNSEEN_SCALES``. -> f32[]"""
    k_band, k_u = jax.random.split(key)
    (lo0, hi0), (lo1, hi1) = UNSEEN_SCALES
    low = jnp.where(jax.random.bernoulli(k_band), lo1, lo0)
    high = jnp.where(low == lo1, hi1, hi0)
    return jax.random.uniform(k_u, (), minval=low, maxval=high)


def box_bounds(size: jax.Array) -> tuple:
    """A box geom's bounding-sphere radius and local AABB half-extents, as MuJoCo compiles them.
    size f32[..., 3] half-extents -> (f32[...], f32[..., 3])"""
    return jnp.linalg.norm(size, axis=-1), size


class ProbedTask(BoundTask):
    """A task with a generalization probe (see the module docstring). Everything the wrapper does
    not change (name, instruction, camera, success, the expert's ids) is the base task's: the
    reset keys, statistics and expert of ``task.name`` apply unchanged."""

    def __init__(self, task, probe: str):
        self.base, self.probe = task, probe
        self.objects = task.objects
        if probe == "distractor":
            self.objects = (task.objects + object_xml(DISTRACTOR) if isinstance(task.objects, str)
                            else (*task.objects, DISTRACTOR))

    def __getattr__(self, attr):  # name, num_arms, camera, press_threshold, ...: the base task's
        if attr in ("base", "probe"):
            raise AttributeError(attr)
        return getattr(self.base, attr)

    def lookup(self, model, scene) -> dict:
        base_ids = self.base.bind(model, scene) if hasattr(self.base, "bind") else {}
        task_objects = [n for n in scene.object_body_ids if n != DISTRACTOR.name]
        geoms = np.array([g for n in task_objects for g in scene.object_geom_ids[n]], np.int32)
        probe = dict(object_geoms=geoms)
        if self.probe == "size":
            probe["size_geom"] = int(model.geom(SIZE_GEOMS[self.name]).id)
        if self.probe == "distractor":
            body = scene.object_body_ids[DISTRACTOR.name]
            # each task object's footprint: the widest horizontal reach of its geoms' bounding spheres
            reach = [max(float(np.linalg.norm(model.geom_pos[g][:2]) + model.geom_rbound[g])
                         for g in scene.object_geom_ids[n]) for n in task_objects]
            probe.update(distractor_adr=_common.free_joint_qpos_adr(model, body),
                         object_adrs=np.array([_common.free_joint_qpos_adr(model, scene.object_body_ids[n])
                                               for n in task_objects], np.int32),
                         object_reach=np.array(reach, np.float32))
        return {**base_ids, "probe": probe}

    def init(self, key, model, scene) -> TaskInit:
        init = self.base.init(key, model, scene)
        ids, k = self.ids["probe"], jax.random.fold_in(key, PROBE_STREAM)
        info, qpos = dict(init.info), init.qpos
        if self.probe == "colour":
            pick = jax.random.randint(k, (len(ids["object_geoms"]),), 0, len(UNSEEN_COLOURS))
            info["probe_rgb"] = jnp.asarray(UNSEEN_COLOURS)[pick]
        elif self.probe == "size":
            info["probe_scale"] = sample_scale(k)
        else:
            qpos = _common.place_free_body(qpos, ids["distractor_adr"], *self._distractor_pose(k, qpos))
        return TaskInit(qpos=qpos, qvel=init.qvel, info=info)

    def _distractor_pose(self, key, qpos) -> tuple:
        """The distractor's position f32[3] and heading f32[]: the first of ``DISTRACTOR_CANDIDATES`` random
        positions in the region clear of every task object, or the clearest one if none is."""
        ids = self.ids["probe"]
        k_xy, k_yaw = jax.random.split(key)
        low, high = DISTRACTOR_REGION[self.name]
        xy = jax.random.uniform(k_xy, (DISTRACTOR_CANDIDATES, 2), minval=jnp.asarray(low), maxval=jnp.asarray(high))
        objects = jnp.stack([qpos[a:a + 2] for a in ids["object_adrs"]])  # [O, 2]
        gap = jnp.linalg.norm(xy[:, None] - objects[None], axis=-1) - ids["object_reach"] - float(
            np.linalg.norm(DISTRACTOR_HALF))  # [C, O]
        margin = jnp.min(gap, axis=1)
        clear = margin >= DISTRACTOR_CLEARANCE
        best = jnp.where(jnp.any(clear), jnp.argmax(clear), jnp.argmax(margin))
        pos = jnp.array([xy[best, 0], xy[best, 1], DISTRACTOR_HALF[2]])
        return pos, jax.random.uniform(k_yaw, (), minval=-jnp.pi, maxval=jnp.pi)

    def update_info(self, info, data, tactile):
        probe_keys = {k: v for k, v in info.items() if k.startswith("probe_")}
        base = {k: v for k, v in info.items() if not k.startswith("probe_")}
        return {**self.base.update_info(base, data, tactile), **probe_keys}

    def success(self, info, data):
        return self.base.success(info, data)

    def progress(self, info, data):
        return self.base.progress(info, data)

    def physics(self, model, info) -> dict:
        base_physics = getattr(self.base, "physics", None)
        fields = dict(base_physics(model, info)) if base_physics is not None else {}
        ids = self.ids["probe"]
        if self.probe == "colour":
            rgba = jnp.asarray(model.geom_rgba)
            fields["geom_rgba"] = rgba.at[ids["object_geoms"], :3].set(info["probe_rgb"])
        elif self.probe == "size":
            g = ids["size_geom"]
            size = jnp.asarray(model.geom_size)
            scaled = size[g] * jnp.array([info["probe_scale"], info["probe_scale"], 1.0])
            rbound, half = box_bounds(scaled)
            aabb = jnp.asarray(model.geom_aabb)
            fields.update(geom_size=size.at[g].set(scaled),
                          geom_rbound=jnp.asarray(model.geom_rbound).at[g].set(rbound),
                          geom_aabb=aabb.at[g, 3:].set(half))
        return fields
