"""The evaluation baseline with MuJoCo C physics: one environment, one control step at a time.

``run_mujoco_loop`` drives the same episodes as ``rollout.make_fused_evaluation`` the way a
conventional robot-learning harness would: a Python loop over episodes and control steps,
the physics stepped by MuJoCo's C library (``mujoco.mj_step`` on an ``MjData``), and the
jitted policy called once per step for a single environment. It is the reference point for
the fused program's speed.

What runs where, per control step:

* C (MuJoCo, double precision): the ``env.substeps`` physics steps (``mj_step``), the final
  ``mj_forward`` that brings kinematics and contacts to the post-step instant (the rig's
  ``step`` does the same with ``mjx.forward``), and writing the joint targets into
  ``MjData.ctrl`` (what ``control.apply_targets`` does in MJX).
* Host copies: ``mjx.put_data`` of the C state, once after each of the last
  ``env.tactile_window - 1`` substeps (their pad forces enter the tactile average) and once
  after the final forward (that copy is the step's state: it feeds ``update_info``, success,
  progress and the next observation).
* JAX (each a separately jitted function of one environment, on the MJX copy), once per
  policy call (every ``controller.actions_per_call`` steps): the
  observation (``env.observe``: the camera is a JAX ray caster, the point cloud an FPS),
  the policy; every step: the IK (``control.ik_targets``), the pad-frame contact forces and tactile
  features, and the task's ``update_info`` / ``success`` / ``progress``.

The episode's start is the rig's own ``env.reset(key)`` copied to C with ``mjx.get_data``,
so both programs begin from the same state; from then on the two physics engines differ
slightly (C MuJoCo in float64 with its own contact generation, MJX in float32 with a fixed
contact layout), so trajectories agree closely but not bit for bit.
"""
from __future__ import annotations

import copy
from typing import Optional, Union

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mla_jax.evaluation.rollout import Controller, EpisodeOutcome, PolicyBundle, call_keys, mla_policy_controller
from mla_jax.sim import control
from mla_jax.sim import tactile as tactile_lib
from mla_jax.sim.env import RigEnv


def _add_axis(tree):
    return jax.tree_util.tree_map(lambda x: x[None], tree)


class _CSteppedEnv:
    """The jitted single-environment pieces around a C ``MjData`` (built once per run)."""

    def __init__(self, env: RigEnv, controller: Controller):
        self.env = env
        m, mx, arms = env.mj_model, env.mjx_model, env.scene.arms
        pads, sites = tactile_lib.arm_pad_ids(arms)
        self.reset = jax.jit(env.reset)
        self.observe = (jax.jit(lambda s: _add_axis(env.observe(s, render=controller.renders)))
                        if controller.observes else (lambda s: None))
        self.act = jax.jit(lambda c, s, o, k: controller.chunk(c, _add_axis(s), o, k))
        self.ik = jax.jit(lambda d, a: control.ik_targets(mx, d, arms, a[0], reference=env.action_reference))
        self.pad_forces = jax.jit(lambda d: tactile_lib.pad_frame_forces(mx, d, pads, sites))
        self.finish = jax.jit(env.finish_step)  # the rig's own step tail, after C physics
        self.success, self.progress = jax.jit(env.success), jax.jit(env.progress)
        # actuator ids as numpy index arrays for writing MjData.ctrl in place
        self.arm_ctrl = [np.asarray(a.arm_actuator_ids) for a in arms]
        self.grip_ctrl = [a.gripper_actuator_id for a in arms]
        self.mj_model = m

    def put(self, mj_data: mujoco.MjData) -> mjx.Data:
        return mjx.put_data(self.mj_model, mj_data)

    def write_targets(self, mj_data: mujoco.MjData, arm_targets, finger_targets) -> None:
        arm_targets, finger_targets = np.asarray(arm_targets), np.asarray(finger_targets)
        for i, (ids, grip) in enumerate(zip(self.arm_ctrl, self.grip_ctrl)):
            mj_data.ctrl[ids] = arm_targets[i]
            mj_data.ctrl[grip] = finger_targets[i]


def episode_mj_model(env: RigEnv, info: dict) -> mujoco.MjModel:
    """The C model of one episode: ``env.mj_model``, or a copy carrying the task's hidden per-episode
    physics (the same fields ``RigEnv.episode_model`` replaces in MJX)."""
    physics = getattr(env.task, "physics", None)
    fields = physics(env.mjx_model, info) if physics is not None else {}
    if not fields:
        return env.mj_model
    m = copy.deepcopy(env.mj_model)
    for field, value in fields.items():
        getattr(m, field)[...] = np.asarray(value, dtype=getattr(m, field).dtype)
    return m


def run_mujoco_episode(stepper: _CSteppedEnv, controller: Controller, key: jax.Array, env_key: jax.Array,
                       num_steps: int) -> tuple:
    """One episode with C physics. -> (success bool, progress float, length int, final SimState,
    final ``MjData``); length counts control steps until the first success (num_steps if none).
    ``env_key`` is this environment's policy key; call c gets ``rollout.call_keys(env_key[None], c)``."""
    env = stepper.env
    state = stepper.reset(key)
    m = episode_mj_model(env, state.info)
    mj_data = mjx.get_data(m, state.data)
    # get_data copies the state, not a consistent constraint set: let C rebuild contacts and
    # constraints at the same instant, as the rig's reset ends in mjx.forward
    mujoco.mj_forward(m, mj_data)
    state = state.replace(data=stepper.put(mj_data))
    carry, first = controller.init(1), num_steps
    window = env.tactile_window - 1
    k = controller.actions_per_call
    for t in range(num_steps):
        if t % k == 0:  # a policy call covers the next k control steps (its action chunk)
            chunk, carry = stepper.act(carry, state, stepper.observe(state), call_keys(env_key[None], t // k))
        arm_t, finger_t = stepper.ik(state.data, chunk[:, t % k])
        stepper.write_targets(mj_data, arm_t, finger_t)
        forces = []
        for s in range(env.substeps):
            mujoco.mj_step(m, mj_data)
            if s >= env.substeps - window:
                forces.append(stepper.pad_forces(stepper.put(mj_data)))
        mujoco.mj_forward(m, mj_data)
        window_forces = jnp.stack(forces) if forces else jnp.zeros((0, 2 * env.num_arms, 3), jnp.float32)
        state = stepper.finish(state, stepper.put(mj_data), window_forces)
        if first == num_steps and bool(stepper.success(state)):
            first = t + 1
    return bool(stepper.success(state)), float(stepper.progress(state)), first, state, mj_data


def run_mujoco_loop(env: RigEnv, controller_or_policy: Union[Controller, PolicyBundle], keys: jax.Array,
                    policy_key: jax.Array, num_steps: Optional[int] = None, *,
                    ddim_steps: Optional[int] = None) -> EpisodeOutcome:
    """The episodes of ``keys`` (one PRNG key each, [B]) run one after another with C physics.

    controller_or_policy: a ``Controller`` (called with batch size 1), or a ``PolicyBundle``,
    wrapped with ``mla_policy_controller`` (``ddim_steps`` defaults to the config's).
    Environment i's policy key is ``jax.random.split(policy_key, B)[i]``, as in the fused evaluator
    and ``rollout.run_python_loop``. Returns the same ``EpisodeOutcome`` (numpy fields, no frames).
    """
    if isinstance(controller_or_policy, PolicyBundle):
        steps = ddim_steps or controller_or_policy.config.num_ddim_steps
        controller = mla_policy_controller(controller_or_policy, env.instruction, 1, num_steps=steps)
    elif isinstance(controller_or_policy, Controller):
        controller = controller_or_policy
    else:
        raise TypeError(
            f"controller_or_policy must be a Controller or a PolicyBundle, got {type(controller_or_policy).__name__}"
        )
    keys = jnp.asarray(keys)
    if keys.ndim != 2 and not jnp.issubdtype(keys.dtype, jax.dtypes.prng_key):
        raise ValueError(f"keys must be a batch of PRNG keys [B, 2], got shape {keys.shape}")
    horizon = num_steps or env.episode_length
    stepper = _CSteppedEnv(env, controller)
    success, progress, length = [], [], []
    env_keys = jax.random.split(policy_key, keys.shape[0])
    for i in range(keys.shape[0]):
        ok, prog, first, _, _ = run_mujoco_episode(stepper, controller, keys[i], env_keys[i], horizon)
        success.append(ok)
        progress.append(prog)
        length.append(first)
    return EpisodeOutcome(
        success=np.array(success),
        progress=np.array(progress, np.float32),
        length=np.array(length, np.int32),
    )
