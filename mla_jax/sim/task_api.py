"""What a task gives the rig: objects, initial conditions, event tracking, success and progress.

A task is any object with the attributes and methods of ``Task``; the environment
(``mla_jax.sim.env.make_env``) builds the scene from it and calls its functions inside the
jitted, vmapped step, so they must be pure JAX on arrays (no Python branching on values).

Tasks that read ids of their model derive from ``BoundTask``: the environment binds them once,
when it is built. Timing: ``init`` runs inside ``reset``; ``update_info`` runs at the end of every control step
(after physics, with that step's tactile readings); ``success``/``progress`` read the state after
any step. ``episode_length`` counts control steps.
"""
from __future__ import annotations

from typing import Dict, Optional, Protocol, Sequence, Union, runtime_checkable

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from mla_jax.sim.scene import CameraSpec, ObjectSpec, SceneInfo

Info = Dict[str, jax.Array]


@flax.struct.dataclass
class TaskInit:
    """Initial condition of one episode.

    qpos: f32[nq] full-model positions (arm joints, fingers, object free joints);
    qvel: f32[nv]; info: the task's event-tracking arrays (fixed shapes and dtypes, since
    they travel through ``lax.scan``).
    """

    qpos: jax.Array
    qvel: jax.Array
    info: Info


@runtime_checkable
class Task(Protocol):
    """Interface a manipulation task implements.

    Optional attributes read with defaults: ``camera: CameraSpec`` (main camera, default
    ``CameraSpec()``), ``wrist_camera: bool`` (False), ``extra_xml: str`` (""; sensors,
    equalities or contact excludes added to the model), ``physics(model, info) -> dict`` (none:
    every episode steps the scene's model; see ``RigEnv.episode_model``: hidden per-episode
    physical parameters, sampled in ``init`` into ``info`` and kept there by ``update_info``),
    ``max_contact_points: int`` (none: MJX solves every contact its collision functions can
    emit; a cap keeps the deepest that many per step, see ``mla_jax.sim.scene.PhysicsSpec``:
    for scenes with many candidate pairs of which few ever touch at once; MuJoCo C ignores it),
    ``action_reference: str`` ("measured": an action's deltas add to the measured tcp pose;
    "command": to the commanded one, see ``mla_jax.sim.control``).
    """

    name: str
    num_arms: int
    instruction: str
    episode_length: int
    objects: Union[Sequence[ObjectSpec], str]

    def init(self, key: jax.Array, model: mujoco.MjModel, scene: SceneInfo) -> TaskInit:
        """Samples the initial condition (start from ``scene.home_qpos``)."""

    def update_info(self, info: Info, data: mjx.Data, tactile: jax.Array) -> Info:
        """Event tracking after a control step; ``tactile`` is f32[A, 12] (noise-free)."""

    def success(self, info: Info, data: mjx.Data) -> jax.Array:
        """bool[] whether the episode has succeeded so far."""

    def progress(self, info: Info, data: mjx.Data) -> jax.Array:
        """f32[] in [0, 1]: how far along the task is (for partial-credit reports)."""


class BoundTask:
    """Base of tasks that read MuJoCo ids of their model (bodies, geoms, qpos addresses).

    ``bind(model, scene)`` resolves them once, when the environment is built (``RigEnv`` calls it,
    as mujoco_playground's ``_post_init`` does), and keeps them as ``ids``: the task's functions and
    its scripted expert read ``ids``, static ints, never a lookup inside traced code. Subclasses
    implement ``lookup(model, scene) -> dict``.
    """

    _ids: Optional[dict] = None

    def lookup(self, model: mujoco.MjModel, scene: SceneInfo) -> dict:
        raise NotImplementedError(f"{type(self).__name__}.lookup(model, scene) -> dict of the ids it reads")

    def bind(self, model: mujoco.MjModel, scene: SceneInfo) -> dict:
        self._ids = self.lookup(model, scene)
        return self._ids

    @property
    def ids(self) -> dict:
        if self._ids is None:
            raise RuntimeError(f"{type(self).__name__} is not bound to a model yet: build its environment with "
                               "make_env(task), or call task.bind(model, scene)")
        return self._ids


class FreeTask:
    """A scene with objects but no goal: the arms start at home and nothing is tracked.

    Used to exercise the rig itself (tests, benchmarks) and as a minimal example of ``Task``.
    """

    def __init__(
        self,
        objects: Union[Sequence[ObjectSpec], str] = (),
        *,
        num_arms: int = 1,
        episode_length: int = 50,
        instruction: str = "do nothing",
        camera: CameraSpec = CameraSpec(),
        wrist_camera: bool = False,
        name: str = "free",
    ):
        self.name = name
        self.num_arms = num_arms
        self.instruction = instruction
        self.episode_length = episode_length
        self.objects = objects
        self.camera = camera
        self.wrist_camera = wrist_camera

    def init(self, key, model, scene):
        del key
        return TaskInit(
            qpos=jnp.asarray(scene.home_qpos, jnp.float32),
            qvel=jnp.zeros((model.nv,), jnp.float32),
            info={"max_normal_force": jnp.zeros((), jnp.float32)},
        )

    def update_info(self, info, data, tactile):
        del data
        peak = jnp.max(tactile[:, jnp.array([0, 6])])
        return {"max_normal_force": jnp.maximum(info["max_normal_force"], peak)}

    def success(self, info, data):
        return jnp.zeros((), bool)

    def progress(self, info, data):
        return jnp.zeros((), jnp.float32)
