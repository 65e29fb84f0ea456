"""The rig as pure functions: ``reset(key)``, ``step(state, action)``, ``observe(state)``.

All three are jit-, vmap- and scan-friendly: the environment object only holds static
things (the compiled MuJoCo/MJX models, ids, the task), and every per-episode quantity lives
in ``SimState``. Randomness comes from the state's key, so an episode is a deterministic
function of its reset key and actions.

One control step (``control_dt``, default 100 ms = 10 Hz) = IK on the measured pose -> joint
targets into the position servos -> ``substeps`` MJX physics steps (``lax.scan``) -> tactile
``mjx.forward`` on the final state -> tactile readings (pad forces averaged over the last
``tactile_window`` substeps and the final state) -> the task's ``update_info``.

Observation (``RigObservation``, one environment; add a leading axis under vmap):
``image``/``wrist_image`` are uint8 [H, W, 3] (the RLDS storage type; divide by 255 for the
model's float [0, 1]); the wrist image is zeros when the scene has no wrist camera;
the rest follows the rig's RLDS schema (see ``mla_jax.sim.rlds_writer``). Kinematic fields
are those MJX computed at the start of the last physics step (5 ms old), the same instant as
the contact forces.
"""
from __future__ import annotations

from typing import Callable, Optional

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from mla_jax.sim import batching, camera as camera_lib
from mla_jax.sim import control, tactile as tactile_lib
from mla_jax.sim.scene import ARM_JOINTS, PhysicsSpec, SceneInfo, build_scene
from mla_jax.sim.task_api import Task, TaskInit
from mla_jax.types import ACTION_DIM_PER_ARM, TACTILE_DIM_PER_ARM


@flax.struct.dataclass
class SimState:
    data: mjx.Data
    step: jax.Array  # i32[] control steps taken
    key: jax.Array  # PRNG key for the next step's noise
    info: dict  # the task's event-tracking arrays
    tactile: jax.Array  # f32[A, 12] noise-free readings of the last control step
    pad_force: jax.Array  # f32[2A, 3] their pad-frame forces (t1, t2, n), window-averaged


@flax.struct.dataclass
class RigObservation:
    image: jax.Array  # u8[H, W, 3] main camera
    wrist_image: jax.Array  # u8[H, W, 3] (zeros without a wrist camera)
    depth: jax.Array  # f32[H, W] z-depth (m), 0 on a miss
    point_cloud: jax.Array  # f32[N, 3] world frame, cropped + FPS
    num_valid_points: jax.Array  # i32[] valid points before FPS (the cloud repeats if < N)
    tactile: jax.Array  # f32[A, 12]
    state: jax.Array  # f32[A*7]
    joint_pos: jax.Array  # f32[A*9]
    joint_vel: jax.Array  # f32[A*9]
    fingertip_pos: jax.Array  # f32[A, 3]
    intrinsics: jax.Array  # f32[3, 3]
    extrinsics: jax.Array  # f32[4, 4] world -> camera (OpenCV)
    object_pose: jax.Array  # f32[O*7] each task object's world xyz + quaternion (privileged)


@flax.struct.dataclass
class Trajectory:
    observation: Optional[RigObservation]  # fields [T, ...] (None without observations)
    action: jax.Array  # f32[T, A*7]
    success: jax.Array  # bool[T] after each step
    progress: jax.Array  # f32[T] after each step


class RigEnv:
    """A task's scene compiled for MJX, with pure ``reset``/``step``/``observe``.

    ``wrist_camera`` adds (True) or drops (False) the camera on arm 0's hand whatever the task
    says (None: the task's ``wrist_camera``); a policy that reads ``wrist_image`` needs it on.
    ``physics``: the solver settings (default: ``PhysicsSpec()`` with the task's
    ``max_contact_points``, when it declares one).
    """

    def __init__(
        self,
        task: Task,
        *,
        control_dt: float = 0.1,
        physics: Optional[PhysicsSpec] = None,
        num_points: int = 1024,
        tactile_noise_std: float = 0.0,
        tactile_window: int = 4,
        workspace: camera_lib.Workspace = camera_lib.Workspace(),
        wrist_camera: Optional[bool] = None,
    ):
        for attr in ("name", "num_arms", "instruction", "episode_length", "objects", "init"):
            if not hasattr(task, attr):
                raise TypeError(f"task {task!r} lacks {attr!r} (see mla_jax.sim.task_api.Task)")
        if physics is None:  # the task's own contact cap, if it declares one (see Task)
            physics = PhysicsSpec(max_contact_points=getattr(task, "max_contact_points", None))
        substeps = round(control_dt / physics.timestep)
        if substeps < 1 or abs(substeps * physics.timestep - control_dt) > 1e-9:
            raise ValueError(
                f"control_dt {control_dt} must be a multiple of the physics timestep {physics.timestep}"
            )
        self.task = task
        self.xml, self.scene = build_scene(
            task.num_arms,
            task.objects,
            getattr(task, "camera", camera_lib.CameraSpec()),
            wrist_camera=getattr(task, "wrist_camera", False) if wrist_camera is None else wrist_camera,
            physics=physics,
            extra_xml=getattr(task, "extra_xml", ""),
        )
        self.mj_model = mujoco.MjModel.from_xml_string(self.xml)
        if hasattr(task, "bind"):  # a BoundTask: its ids are resolved once, here, not inside a trace
            task.bind(self.mj_model, self.scene)
        self.mjx_model = mjx.put_model(self.mj_model)
        self.control_dt = control_dt
        self.substeps = substeps
        self.num_points = num_points
        self.tactile_noise_std = tactile_noise_std
        if not 1 <= tactile_window <= substeps + 1:
            raise ValueError(f"tactile_window must be in [1, substeps + 1 = {substeps + 1}], got {tactile_window}")
        self.tactile_window = tactile_window
        self._pads = tactile_lib.arm_pad_ids(self.scene.arms)
        self.workspace = workspace
        # what an action's deltas are added to (mla_jax.sim.control): the task's choice
        self.action_reference = getattr(task, "action_reference", "measured")

    @property
    def num_arms(self) -> int:
        return self.scene.num_arms

    @property
    def num_objects(self) -> int:
        return len(self.scene.object_body_ids)

    @property
    def action_dim(self) -> int:
        return ACTION_DIM_PER_ARM * self.scene.num_arms

    @property
    def instruction(self) -> str:
        return self.task.instruction

    @property
    def episode_length(self) -> int:
        return self.task.episode_length

    # ----------------------------------------------------------------------------------
    def reset(self, key: jax.Array) -> SimState:
        """A fresh episode from ``key`` (the task samples its initial condition)."""
        m, scene = self.mjx_model, self.scene
        init, k_state = self._task_init(key)
        qpos = jnp.asarray(init.qpos, jnp.float32)
        if qpos.shape != (self.mj_model.nq,):
            raise ValueError(f"task {self.task.name!r}: TaskInit.qpos has shape {qpos.shape}, model nq={self.mj_model.nq}")
        qvel = jnp.asarray(init.qvel, jnp.float32)
        if qvel.shape != (self.mj_model.nv,):
            raise ValueError(f"task {self.task.name!r}: TaskInit.qvel has shape {qvel.shape}, model nv={self.mj_model.nv}")
        m = self.episode_model(init.info)
        d = mjx.make_data(m).replace(qpos=qpos, qvel=qvel)
        arm_q = jnp.stack([qpos[jnp.array(a.joint_qpos_adr[:ARM_JOINTS])] for a in scene.arms])
        fingers = jnp.stack([qpos[a.joint_qpos_adr[ARM_JOINTS]] for a in scene.arms])
        d = control.apply_targets(d, scene.arms, arm_q, fingers)
        d = mjx.forward(m, d)
        force = tactile_lib.pad_frame_forces(m, d, *self._pads)
        return SimState(
            data=d, step=jnp.zeros((), jnp.int32), key=k_state, info=init.info,
            tactile=self._tactile(force), pad_force=force,
        )

    def initial_info(self, key: jax.Array) -> dict:
        """The task's ``info`` at the start of the episode ``reset(key)`` begins, physics not run:
        its event trackers and any hidden per-episode parameter (e.g. press_stamp_hidden's
        ``spring_stiffness``), so analyses can recover what each evaluated episode drew."""
        return self._task_init(key)[0].info

    def _task_init(self, key: jax.Array) -> tuple[TaskInit, jax.Array]:
        """The task's initial condition for ``key`` and the key left for the episode's noise."""
        k_init, k_state = jax.random.split(key)
        return self.task.init(k_init, self.mj_model, self.scene), k_state

    def episode_model(self, info: dict) -> mjx.Model:
        """The MJX model one episode runs: the scene's, with the task's hidden physical parameters
        applied. A task with per-episode physics samples them in ``init`` into its ``info`` and
        defines ``physics(model, info) -> {field: array}``, the ``mjx.Model`` fields to replace
        (e.g. ``body_mass``); under ``vmap`` each environment then steps its own model."""
        physics = getattr(self.task, "physics", None)
        fields = physics(self.mjx_model, info) if physics is not None else {}
        return self.mjx_model.replace(**fields) if fields else self.mjx_model

    def _tactile(self, force: jax.Array) -> jax.Array:
        return tactile_lib.features_from_forces(force).reshape(self.scene.num_arms, TACTILE_DIM_PER_ARM)

    def step(self, state: SimState, action: jax.Array) -> SimState:
        """One control step. action: f32[A*7] (see ``mla_jax.sim.control``)."""
        m, scene = self.episode_model(state.info), self.scene
        action = jnp.asarray(action, jnp.float32)
        arm_t, finger_t = control.ik_targets(m, state.data, scene.arms, action, reference=self.action_reference)
        d = control.apply_targets(state.data, scene.arms, arm_t, finger_t)

        def physics(d, _):
            d = mjx.step(m, d)
            return d, tactile_lib.pad_frame_forces(m, d, *self._pads)

        d, forces = jax.lax.scan(physics, d, None, length=self.substeps)  # forces f32[substeps, 2A, 3]
        # mjx.step leaves kinematics and contact forces at the pre-integration positions; one
        # forward pass makes pose, contacts, tactile and images describe the same instant.
        d = mjx.forward(m, d)
        return self.finish_step(state, d, forces[self.substeps - self.tactile_window + 1 :])

    def finish_step(self, prev: SimState, data: mjx.Data, window_forces: jax.Array) -> SimState:
        """The end of a control step once physics ran and ``data`` was forwarded to the post-step
        instant: the tactile average, the task's events, the key and the counter. Shared by
        :meth:`step` and any other physics engine stepping the same scene (the MuJoCo-C loop of
        ``mla_jax.evaluation.mujoco_loop``).

        window_forces: f32[W-1, 2A, 3] pad-frame forces after the last W-1 substeps
        (W = ``tactile_window``); the forces at ``data`` complete the window.
        """
        last = tactile_lib.pad_frame_forces(self.episode_model(prev.info), data, *self._pads)[None]
        force = jnp.mean(jnp.concatenate([window_forces, last]), 0)
        tac = self._tactile(force)
        info = self.task.update_info(prev.info, data, tac)
        key, _ = jax.random.split(prev.key)
        return SimState(data=data, step=prev.step + 1, key=key, info=info, tactile=tac, pad_force=force)

    def observe(self, state: SimState, *, render: bool = True) -> RigObservation:
        """Renders the cameras and reads the sensors (noise drawn from the state's key).

        With ``render=False`` the camera fields (images, depth, point cloud) are zeros with
        ``num_valid_points = 0`` and nothing is ray cast: for policies that read only the
        proprioceptive, tactile or privileged fields.
        """
        # the episode's model: a probe's colours and sizes (mla_jax.sim.probes) are what the cameras see
        m, d, scene = self.episode_model(state.info), state.data, self.scene
        cam = scene.main_camera
        if render:
            rgb, depth, points, geom_id = camera_lib.render(m, d, cam, scene.camera_ids[0])
            cloud, n_valid = camera_lib.camera_point_cloud(
                m, d, cam, scene.camera_ids[0], self.num_points, self.workspace, points, geom_id
            )
        else:
            rgb = jnp.zeros((cam.height, cam.width, 3), jnp.float32)
            depth = jnp.zeros((cam.height, cam.width), jnp.float32)
            cloud, n_valid = jnp.zeros((self.num_points, 3), jnp.float32), jnp.zeros((), jnp.int32)
        if render and len(scene.cameras) > 1:
            wrist_rgb, _, _, _ = camera_lib.render(m, d, scene.cameras[1], scene.camera_ids[1])
        else:
            wrist_rgb = jnp.zeros_like(rgb)
        if self.tactile_noise_std > 0:
            tac = tactile_lib.features_from_forces(
                state.pad_force, noise_std=self.tactile_noise_std, key=jax.random.fold_in(state.key, 1)
            ).reshape(scene.num_arms, TACTILE_DIM_PER_ARM)
        else:
            tac = state.tactile
        qadr = jnp.array([q for a in scene.arms for q in a.joint_qpos_adr])
        vadr = jnp.array([v for a in scene.arms for v in a.joint_dof_adr])
        tips = jnp.stack(
            [0.5 * (d.site_xpos[a.left_pad_site_id] + d.site_xpos[a.right_pad_site_id]) for a in scene.arms]
        )
        return RigObservation(
            image=_to_uint8(rgb),
            wrist_image=_to_uint8(wrist_rgb),
            depth=depth.astype(jnp.float32),
            point_cloud=cloud,
            num_valid_points=n_valid,
            tactile=tac,
            state=control.arm_state(d, scene.arms),
            joint_pos=d.qpos[qadr].astype(jnp.float32),
            joint_vel=d.qvel[vadr].astype(jnp.float32),
            fingertip_pos=tips.astype(jnp.float32),
            intrinsics=jnp.asarray(camera_lib.intrinsics(cam)),
            extrinsics=camera_lib.extrinsics(d, scene.camera_ids[0]),
            object_pose=object_pose(d, scene),
        )

    def success(self, state: SimState) -> jax.Array:
        return jnp.asarray(self.task.success(state.info, state.data), bool)

    def progress(self, state: SimState) -> jax.Array:
        return jnp.asarray(self.task.progress(state.info, state.data), jnp.float32)


def object_pose(d: mjx.Data, scene: SceneInfo) -> jax.Array:
    """The task objects' poses, in the scene's object order: f32[O*7] of xyz + quaternion (w, x, y, z).

    A privileged observation (what a motion-capture system would give): a policy fed it in its
    state can be trained and evaluated without perception.
    """
    ids = list(scene.object_body_ids.values())
    if not ids:
        return jnp.zeros((0,), jnp.float32)
    ids = jnp.asarray(ids, jnp.int32)
    return jnp.concatenate([d.xpos[ids], d.xquat[ids]], axis=1).reshape(-1).astype(jnp.float32)


def _to_uint8(rgb: jax.Array) -> jax.Array:
    return jnp.round(jnp.clip(rgb, 0.0, 1.0) * 255.0).astype(jnp.uint8)


def make_env(task: Task, **kwargs) -> RigEnv:
    """Builds the environment of ``task``; keyword arguments go to ``RigEnv``."""
    return RigEnv(task, **kwargs)


PolicyFn = Callable[[SimState, Optional[RigObservation]], jax.Array]


def make_batched_rollout(init_one: Callable, step_one: Callable, num_steps: int, *, devices=None):
    """The rig's one batched-rollout loop: a compiled ``keys [B] -> (final carry, outputs)``.

    Each environment's carry starts as ``init_one(key)`` (its reset state, plus whatever a
    controller keeps: an expert's phase, a noise key) and advances by ``step_one(carry, t) ->
    (carry, out)`` for t = 0 .. num_steps - 1: one ``scan`` over control steps of a ``vmap``
    over environments, split over ``devices`` (default: the host's CPU devices;
    :mod:`mla_jax.sim.batching`). The per-step outputs come back batch-major, ``[B, T, ...]``.
    """

    def run(keys):
        carry = jax.vmap(init_one)(keys)
        final, outs = jax.lax.scan(jax.vmap(step_one, in_axes=(0, None)), carry, jnp.arange(num_steps))
        return final, jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), outs)  # [T, B] -> [B, T]

    return batching.shard_envs(run, 1, devices=devices)


def make_rollout(env: RigEnv, policy_fn: PolicyFn, num_steps: int, *, observe: bool = True, devices=None):
    """A compiled ``keys -> (final_state, Trajectory)`` over a batch of environments
    (:func:`make_batched_rollout`).

    ``policy_fn(state, observation) -> f32[A*7]`` sees one environment (it is vmapped) and
    gets ``None`` as the observation when ``observe`` is False (physics-only rollouts skip
    rendering).

    keys: [B] PRNG keys -> state with [B] leading axes, Trajectory fields [B, T, ...].
    """

    def step_one(state, t):
        obs = env.observe(state) if observe else None
        action = policy_fn(state, obs)
        nxt = env.step(state, action)
        return nxt, Trajectory(observation=obs, action=action, success=env.success(nxt), progress=env.progress(nxt))

    return make_batched_rollout(env.reset, step_one, num_steps, devices=devices)


def rollout(env: RigEnv, policy_fn: PolicyFn, keys: jax.Array, num_steps: int, *, observe: bool = True):
    """Runs ``make_rollout(env, policy_fn, num_steps, observe=observe)(keys)``."""
    return make_rollout(env, policy_fn, num_steps, observe=observe)(keys)
