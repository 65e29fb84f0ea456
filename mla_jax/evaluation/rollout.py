"""Closed-loop evaluation of a policy in the rig as one compiled program.

``make_fused_evaluation`` returns a jitted ``keys -> EpisodeOutcome`` that runs B environments
at once: per control step it renders every environment, turns the rig's observation into the
model's (``rig_to_model_observation``), samples actions with the KV-cached DDIM sampler,
unnormalizes them and steps the physics (IK inside), all inside one ``lax.scan`` over the
episode. ``make_python_loop`` drives the same episodes one environment and one step at a time
from Python, calling the same pieces jitted one by one: a baseline the fused program is
measured against, and a cross-check that both give the same outcomes
(``mla_jax.evaluation.mujoco_loop`` is the other baseline, with MuJoCo C physics).

A policy here is a ``Controller``: ``init(batch) -> carry`` and
``act(carry, states, rig_obs, keys) -> (actions, carry)`` (keys: one PRNG key per environment,
u32[B, 2]) with actions f32[B, k, A*7], the next
``k = actions_per_call`` environment actions (f32[B, A*7] when k = 1). The harnesses call it
once every k control steps and execute its k actions open loop in between (receding-horizon
action chunks, as Diffusion Policy and pi0 execute them), rendering only when the policy is
called. ``mla_policy_controller`` builds one from a checkpoint's model (no carry; it executes
the first k of its H predicted actions), and ``expert_controller`` wraps a task's scripted
expert (its phase machine is the carry), so the harness itself can be tested against the
experts' known success rates.

Keyframe execution (``keyframe_controller``) wraps a policy trained on keyframe actions
(``config.data.action_source=keyframe``, the rig's default): each call's first action is the
next keyframe, a pose delta from the current state plus the keyframe's gripper value; it becomes
an absolute target pose that is servoed to from the *measured* pose over as many control steps
as it takes (the rig's per-step limits clip each delta), the gripper acting on arrival, until it
is reached or a timeout passes; only then is the policy called again, as RLBench's planner
executes PerAct's and MLA's keyframes. The wrapper is itself a Controller with
``actions_per_call=1`` and a per-environment carry (``KeyframeCarry``), calling the policy under
``lax.cond`` at the steps where some environment needs a new target, so it runs in both
harnesses unchanged. ``keyframe_replay_controller`` replays recorded keyframes (a scripted
expert's) as a stand-in policy; ``resolve_execution`` picks the mode from a checkpoint's
action source (evaluate.py ``--execution``).
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from mla_jax.geometry import farthest_point_sample, gather_points
from mla_jax.model.config import MLAConfig
from mla_jax.model.policy import MLAPolicy, sample_actions
from mla_jax.sim import batching, control
from mla_jax.sim.control import wrap_angle
from mla_jax.sim.env import RigEnv, RigObservation, SimState
from mla_jax.sim.experts.base import move_action
from mla_jax.types import Observation

from mla_jax.data.normalization import Bounds, normalize, unnormalize
from mla_jax.evaluation.bundle import PolicyBundle, resolve_execute_steps  # noqa: F401 (re-exported)


@dataclasses.dataclass(frozen=True)
class Controller:
    """A batched closed-loop policy.

    init: ``batch_size -> carry`` (any pytree with leading axis B, or None);
    act: ``(carry, states, rig_obs, keys) -> (actions, carry)``, pure and jittable; ``keys`` are
    u32[B, 2], one PRNG key per environment (the harnesses derive them with :func:`call_keys`);
    actions are f32[B, k, A*7] (or f32[B, A*7] when k = 1), executed over the next k control steps.
    observes: whether ``act`` reads ``rig_obs`` (when False, it gets None).
    renders: whether it reads the camera fields of ``rig_obs`` (when False they are zeros and
      no ray is cast: ``RigEnv.observe(render=False)``).
    actions_per_call: k, the control steps each call covers.
    """

    init: Callable[[int], Any]
    act: Callable[[Any, SimState, Optional[RigObservation], jax.Array], tuple]
    observes: bool = True
    actions_per_call: int = 1
    renders: bool = True

    def __post_init__(self):
        k = self.actions_per_call
        if not isinstance(k, int) or isinstance(k, bool) or k < 1:
            raise ValueError(f"Controller.actions_per_call must be a positive int, got {k!r}")

    def chunk(self, carry, states, rig, key) -> tuple[jax.Array, Any]:
        """``act`` with its actions as f32[B, k, A*7], checked against ``actions_per_call``."""
        actions, carry = self.act(carry, states, rig, key)
        if actions.ndim == 2:
            actions = actions[:, None]
        if actions.ndim != 3 or actions.shape[1] != self.actions_per_call:
            raise ValueError(f"Controller.act returned actions of shape {actions.shape}; expected "
                             f"[B, {self.actions_per_call}, A*7] (actions_per_call={self.actions_per_call})")
        return actions, carry


@flax.struct.dataclass
class EpisodeOutcome:
    success: jax.Array  # bool[B] success at the end of the episode
    progress: jax.Array  # f32[B] progress at the end of the episode
    length: jax.Array  # i32[B] control steps until the first success (episode length if none)
    # Recorded for videos (``record=True``; None otherwise): enough to render any camera at any
    # resolution afterwards (``evaluation.video.render_view``) without ray casting every step.
    qpos: Optional[jax.Array] = None  # f32[B, T, nq] the simulation's positions before each step
    tactile: Optional[jax.Array] = None  # f32[B, T, A, 12] the tactile features before each step
    actions: Optional[jax.Array] = None  # f32[B, T, A*7] the controller's action at each step (the rig clips it)
    # the task's events before each step, {name: [B, T, ...]}: the episode's model of each frame
    # (``RigEnv.episode_model``: wipe_board's wiped cells, a probe's colours) for the videos
    info: Optional[dict] = None


def _resize_intrinsics(k: jax.Array, from_hw: tuple[int, int], to_hw: tuple[int, int]) -> jax.Array:
    """Intrinsics for a resized image. ``mla_jax.geometry`` puts the pixel origin at the image's
    top-left corner, so image coordinates simply scale: u' = s_x u, v' = s_y v."""
    sy, sx = to_hw[0] / from_hw[0], to_hw[1] / from_hw[1]
    return jnp.diag(jnp.array([sx, sy, 1.0], jnp.float32)) @ k


def _model_image(image_u8: jax.Array, size: int) -> jax.Array:
    """u8[B, h, w, 3] -> f32[B, size, size, 3] in [0, 1] (bilinear when the sizes differ)."""
    image = image_u8.astype(jnp.float32) / 255.0
    if image.shape[1:3] != (size, size):
        image = jax.image.resize(image, (image.shape[0], size, size, 3), "bilinear")
    return image


def rig_to_model_observation(
    rig: RigObservation,
    text_tokens: jax.Array,
    text_mask: jax.Array,
    config: MLAConfig,
    state_bounds: Optional[Bounds],
    inputs: Optional[Sequence[str]] = None,
    privileged_state: bool = False,
) -> Observation:
    """Batched rig observation (leading axis B) -> the model's ``Observation``.

    Mirrors the data pipeline's treatment of the rig's RLDS steps: image / 255 resized to the
    model's size (intrinsics rescaled with it), the wrist image likewise when the policy reads it
    (the environment must render it: ``RigEnv(wrist_camera=True)``), the 1024-point cloud reduced by FPS to the
    model's ``num_points``, state normalized by the dataset's state bounds (gripper kept),
    tactile in newtons as stored. text_tokens: i32[B, L], text_mask: bool[B, L].
    ``inputs``: the modalities the policy was trained on (its training config's ``inputs``;
    None: all of ``config.modalities``); the others are zeroed and masked exactly as in
    training (``Observation.keep_only``), so a policy trained without tactile never sees it.
    ``privileged_state``: the objects' poses are appended to the state (as the data pipeline's
    ``DataConfig.privileged_state`` does) before normalization.
    """
    b, h, w, _ = rig.image.shape
    size = config.image_size
    image = _model_image(rig.image, size)
    intrinsics = rig.intrinsics
    if (h, w) != (size, size):
        intrinsics = jax.vmap(lambda k: _resize_intrinsics(k, (h, w), (size, size)))(intrinsics)
    if "wrist_image" in config.modalities:
        wrist = _model_image(rig.wrist_image, size)
    else:  # no slots to fill: the absent placeholder
        wrist = jnp.zeros((b, 1, 1, 3), jnp.float32)
    cloud = rig.point_cloud
    if "point_cloud" not in config.modalities:  # no slots to fill: skip the FPS
        cloud = jnp.zeros((b, config.num_points, 3), jnp.float32)
    elif cloud.shape[1] != config.num_points:
        idx = farthest_point_sample(cloud, config.num_points)
        cloud = gather_points(cloud, idx)
    state = jnp.concatenate([rig.state, rig.object_pose], axis=-1) if privileged_state else rig.state
    state = state if state_bounds is None else normalize(state, state_bounds)
    present = lambda name: jnp.full((b,), name in config.modalities, bool)
    obs = Observation(
        image=image,
        wrist_image=wrist,
        point_cloud=cloud,
        tactile=rig.tactile,
        state=state,
        text_tokens=text_tokens,
        text_mask=text_mask,
        intrinsics=intrinsics,
        extrinsics=rig.extrinsics,
        fingertip_pos=rig.fingertip_pos,
        image_present=present("image"),
        wrist_image_present=present("wrist_image"),
        point_cloud_present=present("point_cloud") & (rig.num_valid_points > 0),
        tactile_present=present("tactile"),
        state_present=present("state"),
    )
    return obs if inputs is None else obs.keep_only(tuple(inputs))


def policy_actions(model: MLAPolicy, bundle: PolicyBundle, params, rig: RigObservation, tokens: jax.Array,
                   mask: jax.Array, key: jax.Array, num_steps: int, noise_scale=1.0) -> jax.Array:
    """The policy's predicted chunks for a batch of rig observations: f32[B, H, A*7] in the
    environment's units (unnormalized with the bundle's action bounds).

    tokens / mask: i32 / bool[B, max_text_len] instruction ids; key: one PRNG key, or one per row.
    ``params`` is passed apart from the bundle so that callers can jit over it (the server) or
    close over it (the evaluator).
    """
    obs = rig_to_model_observation(rig, tokens, mask, bundle.config, bundle.state_bounds, bundle.inputs,
                                   bundle.privileged_state)
    normalized = sample_actions(model, params, obs, key, num_steps=num_steps, noise_scale=noise_scale)
    return normalized if bundle.action_bounds is None else unnormalize(normalized, bundle.action_bounds)


def mla_policy_controller(bundle: PolicyBundle, instruction: str, batch_size: Optional[int] = None,
                          num_steps: int = 4, execute_steps: Optional[int] = None,
                          ensemble: float = 0.0, noise_scale: Optional[float] = None) -> Controller:
    """The MLA policy as a Controller: tokenize once, then per call KV-cached DDIM -> the first
    ``execute_steps`` actions of the predicted chunk (default: the bundle's ``execute_steps``).

    ``ensemble`` (temporal ensembling, as ACT does it; 0 = off): each call's chunk of H actions
    covers the next H steps, so the previous call's actions k..H-1 predicted the steps this call
    executes first. The executed action is ``(1 - ensemble) * new + ensemble * previous`` where
    the previous call has a prediction for the step, the new one alone elsewhere (and on the first
    call). Consecutive diffusion samples disagree (each draws fresh noise); averaging the two
    predictions of a step smooths the switch between chunks without calling the policy more often.

    The instruction's ids are broadcast to whatever batch the controller is called with;
    ``batch_size`` is accepted for symmetry with other controllers and not needed.
    ``noise_scale``: the initial diffusion noise's scale (``policy.sample_actions``; default: the
    bundle's, which its checkpoint recorded).
    """
    del batch_size
    noise_scale = bundle.noise_scale if noise_scale is None else float(noise_scale)
    cfg = bundle.config
    k = resolve_execute_steps(execute_steps or bundle.execute_steps, cfg.action_horizon)
    if not 0.0 <= ensemble < 1.0:
        raise ValueError(f"ensemble must be in [0, 1) (the previous chunk's weight), got {ensemble!r}")
    horizon, width = cfg.action_horizon, cfg.action_dim
    # truncate as the training pipeline does (DataConfig.truncate_text), so the model sees the same ids
    tokens, mask = bundle.tokenizer.batch_encode([instruction], cfg.max_text_len, truncate=True)
    tokens, mask = jnp.asarray(tokens, jnp.int32), jnp.asarray(mask, bool)
    model = MLAPolicy(cfg)

    def init(b):
        if not ensemble:
            return None
        # the previous chunk f32[B, H, A*7] and whether there is one bool[B]
        return jnp.zeros((b, horizon, width), jnp.float32), jnp.zeros((b,), bool)

    def act(carry, states: SimState, rig: RigObservation, keys: jax.Array):
        del states
        b = rig.image.shape[0]
        chunk = policy_actions(model, bundle, bundle.params, rig, jnp.broadcast_to(tokens, (b,) + tokens.shape[1:]),
                               jnp.broadcast_to(mask, (b,) + mask.shape[1:]), keys, num_steps, noise_scale)
        if not ensemble:
            return chunk[:, :k], carry
        return ensemble_chunks(chunk, *carry, k, ensemble)

    renders = bool(set(bundle.used_inputs) & {"image", "point_cloud"})
    return Controller(init=init, act=act, observes=True, actions_per_call=k, renders=renders)


def ensemble_chunks(chunk: jax.Array, previous: jax.Array, has_previous: jax.Array, k: int,
                    weight: float) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
    """Temporal ensembling of consecutive chunks (``mla_policy_controller(ensemble=...)``).

    chunk, previous: f32[B, H, A] (this call's and the last call's predictions, each from its own
    call's step); has_previous: bool[B]; k: steps executed per call. Returns the k actions to
    execute f32[B, k, A], where each of the first min(k, H - k) is ``(1 - weight) * chunk[j] +
    weight * previous[k + j]`` (the last call's prediction of the same step) for rows with a
    previous chunk, and the new carry ``(chunk, True)``.
    """
    overlap = min(k, chunk.shape[1] - k)
    w = jnp.where(has_previous, weight, 0.0)[:, None, None]
    blended = (1.0 - w) * chunk[:, :overlap] + w * previous[:, k:k + overlap]
    executed = jnp.concatenate([blended, chunk[:, overlap:k]], axis=1)
    return executed, (chunk.astype(jnp.float32), jnp.ones(has_previous.shape, bool))


def expert_controller(env: RigEnv, *, blind: bool | str = False) -> Controller:
    """The task's scripted expert (privileged state, no rendering needed) as a Controller;
    ``blind``: a touch-blind variant (``mla_jax.sim.experts.make_expert``: "depth" or "offset")."""
    from mla_jax.sim.experts import initial_expert_state, make_expert

    expert = make_expert(env, blind=blind)

    def act(carry, states, rig, key):
        del rig, key
        return jax.vmap(expert.act)(carry, states)

    return Controller(
        init=lambda b: jax.vmap(lambda _: initial_expert_state())(jnp.arange(b)), act=act, observes=False
    )


def _first_success_length(success_per_step: jax.Array) -> jax.Array:
    """success_per_step: bool[B, T] -> i32[B] steps until the first success (T if never)."""
    t = success_per_step.shape[1]
    first = jnp.argmax(success_per_step, axis=1) + 1
    return jnp.where(success_per_step.any(axis=1), first, t).astype(jnp.int32)


def _num_calls(horizon: int, k: int) -> int:
    return -(-horizon // k)


def evaluation_keys(seed: int, task_name: str, batch_index: int, batch: int) -> tuple[jax.Array, jax.Array]:
    """(reset keys [batch], policy key) of evaluation batch ``batch_index`` of a task: the episodes
    that evaluate.py, the remote rig client and the benches score (same seed, same episodes)."""
    root = jax.random.fold_in(jax.random.PRNGKey(seed), sum(map(ord, task_name)))
    return (jax.random.split(jax.random.fold_in(root, batch_index), batch),
            jax.random.fold_in(root, 10_000 + batch_index))


def make_control_step(env: RigEnv, horizon: int, *, record: bool = False):
    """One batched control step for ``lax.scan``: ``(states, (action f32[B, D], t)) -> (states, outs)``
    with outs = (success bool[B], progress f32[B]) after the step, plus (qpos, tactile) before it,
    the action and the task's info before it when ``record``. Steps at ``t >= horizon`` leave the
    states unchanged (a chunk may overrun)."""
    step_all = jax.vmap(env.step)

    def control_step(states, inputs):
        action, t = inputs
        nxt = jax.lax.cond(t < horizon, lambda s: step_all(s, action), lambda s: s, states)
        out = (jax.vmap(env.success)(nxt), jax.vmap(env.progress)(nxt))
        if record:
            out = out + (states.data.qpos, states.tactile, action, states.info)
        return nxt, out

    return control_step


@jax.jit  # the one-environment loops call it once per policy call: one dispatch, not a vmap traced anew
def call_keys(env_keys: jax.Array, call: jax.Array) -> jax.Array:
    """The policy keys of one call: u32[B, 2], environment b's from its own key and the call index,
    so an environment's draws do not depend on the batch it runs in (or on the device)."""
    return jax.vmap(jax.random.fold_in, (0, None))(env_keys, call)


def make_fused_evaluation(env: RigEnv, controller: Controller, num_steps: Optional[int] = None, *,
                          record: bool = False, devices=None):
    """A ``(keys [B] PRNG keys, policy_key) -> EpisodeOutcome`` for B environments, compiled once
    per batch size.

    An outer scan over policy calls (one render + one ``act`` each) runs an inner scan over the
    call's k control steps; steps past the episode's horizon (when k does not divide it) leave
    the state unchanged. With ``record`` each step's positions, tactile features, action and task
    info are kept for the videos (rendered afterwards, for the episodes shown only).

    The environments are split over ``devices`` (default: the host's CPU devices, see
    :mod:`mla_jax.sim.batching`); ``policy_key`` is split into one key per environment first and
    the controller gets per-environment keys (:func:`call_keys`), so the outcomes do not depend on
    the number of devices.
    """
    horizon = num_steps or env.episode_length
    k = controller.actions_per_call
    calls = _num_calls(horizon, k)
    control_step = make_control_step(env, horizon, record=record)

    def call(carry, i):
        states, policy_carry, env_keys = carry
        rig = jax.vmap(lambda s: env.observe(s, render=controller.renders))(states) if controller.observes else None
        chunk, policy_carry = controller.chunk(policy_carry, states, rig, call_keys(env_keys, i))
        steps = i * k + jnp.arange(k)
        states, outs = jax.lax.scan(control_step, states, (jnp.swapaxes(chunk, 0, 1), steps))
        return (states, policy_carry, env_keys), outs

    def episodes(keys: jax.Array, env_keys: jax.Array) -> EpisodeOutcome:
        states = jax.vmap(env.reset)(keys)
        carry0 = (states, controller.init(keys.shape[0]), env_keys)
        (final, _, _), outs = jax.lax.scan(call, carry0, jnp.arange(calls))
        # [calls, k, B, ...] -> [B, horizon, ...]
        per_step = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x.reshape((calls * k,) + x.shape[2:])[:horizon], 0, 1),
                                          list(outs))
        recorded = dict(zip(("qpos", "tactile", "actions", "info"), per_step[2:]))
        return EpisodeOutcome(
            success=jax.vmap(env.success)(final),
            progress=jax.vmap(env.progress)(final),
            length=_first_success_length(per_step[0]),
            **recorded,
        )

    split = batching.shard_envs(episodes, 2, devices=devices)

    def run(keys: jax.Array, policy_key: jax.Array) -> EpisodeOutcome:
        return split(keys, jax.random.split(policy_key, keys.shape[0]))

    return run


def make_python_loop(env: RigEnv, controller: Controller, num_steps: Optional[int] = None):
    """A ``(keys, policy_key) -> EpisodeOutcome`` that drives episodes from Python: one environment
    and one control step at a time.

    Each piece (reset, observe, policy, step) is jitted on its own, once, as a robot's control
    loop would call a policy: the policy every k = ``actions_per_call`` steps, its actions
    executed one per step. Nothing is fused across steps or environments. Policy keys are the
    fused program's (:func:`call_keys`), so a policy that draws its noise per row from its keys
    (the MLA policy does) gives the same outcomes as there.
    """
    horizon = num_steps or env.episode_length
    k = controller.actions_per_call
    add_axis = lambda tree: jax.tree_util.tree_map(lambda x: x[None], tree)
    reset = jax.jit(env.reset)
    observe = (jax.jit(lambda s: add_axis(env.observe(s, render=controller.renders))) if controller.observes
               else (lambda s: None))
    act = jax.jit(lambda c, s, o, key: controller.chunk(c, add_axis(s), o, key))
    step = jax.jit(env.step)
    success, progress = jax.jit(env.success), jax.jit(env.progress)

    def run(keys: jax.Array, policy_key: jax.Array) -> EpisodeOutcome:
        results = {"success": [], "progress": [], "length": []}
        env_keys = jax.random.split(policy_key, keys.shape[0])
        for i in range(keys.shape[0]):
            state, carry, first = reset(keys[i]), controller.init(1), horizon
            for t in range(horizon):
                if t % k == 0:
                    chunk, carry = act(carry, state, observe(state), call_keys(env_keys[i:i + 1], t // k))
                state = step(state, chunk[0, t % k])
                if first == horizon and bool(success(state)):
                    first = t + 1
            results["success"].append(bool(success(state)))
            results["progress"].append(float(progress(state)))
            results["length"].append(first)
        return EpisodeOutcome(
            success=np.array(results["success"]),
            progress=np.array(results["progress"], np.float32),
            length=np.array(results["length"], np.int32),
        )

    return run


def run_python_loop(env: RigEnv, controller: Controller, keys: jax.Array, policy_key: jax.Array,
                    num_steps: Optional[int] = None) -> EpisodeOutcome:
    """``make_python_loop(env, controller, num_steps)(keys, policy_key)`` (compiles on each call)."""
    return make_python_loop(env, controller, num_steps)(keys, policy_key)


# ------------------------------------------------------------------------------------------
# Keyframe execution: the policy names the next keyframe, a servo loop drives the arm there.
EXECUTION_MODES = ("chunks", "keyframes")


@flax.struct.dataclass
class KeyframeCarry:
    """Per-environment memory of ``keyframe_controller`` (leading axis B everywhere)."""

    policy: Any  # the wrapped controller's carry
    target: jax.Array  # f32[B, A*7] absolute target per arm: xyz, Euler rpy, gripper command
    hold: jax.Array  # f32[B, A] the gripper command in force until the target pose is reached
    steps: jax.Array  # i32[B] control steps since the policy last gave this environment a target
    arrived: jax.Array  # bool[B] the target pose has been reached (its gripper command is being sent)
    opening: jax.Array  # f32[B, A] measured gripper opening at the previous control step
    fresh: jax.Array  # bool[B] no target yet (the first step calls the policy)
    calls: jax.Array  # i32[B] targets received so far


def rig_measure(env: RigEnv) -> Callable[[SimState], jax.Array]:
    """The measured per-arm state (tcp xyz, Euler rpy, gripper opening) of a batch of rig
    states: ``states -> f32[B, A*7]`` (``mla_jax.sim.control.arm_state``, what the policy's
    ``observation/state`` holds)."""
    arms = env.scene.arms
    return lambda states: jax.vmap(lambda d: control.arm_state(d, arms))(states.data)


def resolve_execution(execution: Optional[str], action_source: str) -> str:
    """How to execute a policy: ``execution`` ('chunks' | 'keyframes') if given, else 'keyframes'
    for a policy trained on keyframe actions (``action_source == 'keyframe'``) and 'chunks' for
    any other (recorded per-step actions, or unknown)."""
    if execution is None or execution == "":
        return "keyframes" if action_source == "keyframe" else "chunks"
    if execution not in EXECUTION_MODES:
        raise ValueError(f"execution must be one of {EXECUTION_MODES}, got {execution!r}")
    return execution


def keyframe_controller(policy: Controller, env, *, pos_tol: float = 0.005, rot_tol: float = 0.05,
                        timeout: int = 15, gripper_tol: float = 0.01, rotation: str = "delta",
                        strategy: str = "cond", max_delta_pos: Optional[float] = None,
                        max_delta_rot: Optional[float] = None,
                        measure: Optional[Callable[[Any], jax.Array]] = None) -> Controller:
    """Keyframe execution of ``policy``, as RLBench's planner executes PerAct's and MLA's keyframes.

    The wrapped policy predicts keyframe actions (``mla_jax.data.actions.keyframe_action_chunks``
    with action_source='keyframe': per arm the pose delta from the current state to the next
    keyframe's state, and that keyframe's gripper value); only the first action of its chunk is
    used. It becomes an absolute target (measured pose + delta; with ``rotation='absolute'`` the
    rpy are the target's own). Then, every control step, the rig gets the delta from the
    *measured* pose to the target, clipped to the rig's per-step limits (``MAX_DELTA_POS`` 5 cm,
    ``MAX_DELTA_ROT`` 0.3 rad, or the tighter ``max_delta_pos``/``max_delta_rot``), with the
    previous gripper command held until the pose is reached (move, then actuate the gripper, as
    RLBench's ``MoveArmThenGripper``). A target is done when every arm is within ``pos_tol``
    metres and ``rot_tol`` radians (each Euler angle) and, if its gripper command differs from
    the held one, the command has been sent and every measured opening moved less than
    ``gripper_tol`` in the last step (the fingers closed on the object or reached the command);
    or after ``timeout`` control steps. An environment whose target is done gets a new one from
    the policy at that step, so every target lasts at least one step.

    Since environments finish their targets at different steps, the result is a controller with
    ``actions_per_call=1`` and a per-environment carry (``KeyframeCarry``). ``strategy='cond'``
    runs the policy (and renders, if it observes) under ``jax.lax.cond`` only at steps where some
    environment needs a target, for the whole batch, and keeps the new targets (and the new
    policy carry) of those environments; ``'select'`` runs it every step and selects the same way
    (no conditional, the policy's full cost every step). Both give the same actions.

    ``env`` supplies ``num_arms``, ``observe`` (the policy's observation is taken inside, so the
    harness need not render every step) and, unless ``measure`` (``states -> f32[B, A*7]``) is
    given, the measured state (``rig_measure``).
    """
    if rotation not in ("delta", "absolute"):
        raise ValueError(f"rotation must be 'delta' or 'absolute', got {rotation!r}")
    if strategy not in ("cond", "select"):
        raise ValueError(f"strategy must be 'cond' or 'select', got {strategy!r}")
    if timeout < 1 or pos_tol <= 0 or rot_tol <= 0:
        raise ValueError(f"keyframe_controller: timeout >= 1, pos_tol > 0, rot_tol > 0 required, got "
                         f"{timeout}, {pos_tol}, {rot_tol}")
    arms = int(env.num_arms)
    measure = measure or rig_measure(env)
    max_pos = control.MAX_DELTA_POS if max_delta_pos is None else min(max_delta_pos, control.MAX_DELTA_POS)
    max_rot = control.MAX_DELTA_ROT if max_delta_rot is None else min(max_delta_rot, control.MAX_DELTA_ROT)
    # per environment and arm: the limited step from the measured pose towards the target
    servo = jax.vmap(jax.vmap(move_action, in_axes=(0, 0, 0, 0, 0, None, None)), in_axes=(0, 0, 0, 0, 0, None, None))

    def init(b: int) -> KeyframeCarry:
        return KeyframeCarry(
            policy=policy.init(b), target=jnp.zeros((b, arms * 7), jnp.float32),
            hold=jnp.zeros((b, arms), jnp.float32), steps=jnp.zeros((b,), jnp.int32),
            arrived=jnp.zeros((b,), bool), opening=jnp.zeros((b, arms), jnp.float32),
            fresh=jnp.ones((b,), bool), calls=jnp.zeros((b,), jnp.int32))

    def reached(target, pose):  # f32[B, A, 7] each -> bool[B]
        pos_ok = jnp.linalg.norm(target[..., :3] - pose[..., :3], axis=-1) < pos_tol
        rot_ok = jnp.max(jnp.abs(wrap_angle(target[..., 3:6] - pose[..., 3:6])), axis=-1) < rot_tol
        return jnp.all(pos_ok & rot_ok, axis=-1)

    def targets_from_policy(c: KeyframeCarry, states, pose, key):
        rig = (jax.vmap(lambda s: env.observe(s, render=policy.renders))(states) if policy.observes else None)
        actions, policy_carry = policy.chunk(c.policy, states, rig, key)
        a = actions[:, 0].reshape(pose.shape)  # the next keyframe
        rpy = wrap_angle(pose[..., 3:6] + a[..., 3:6]) if rotation == "delta" else a[..., 3:6]
        target = jnp.concatenate([pose[..., :3] + a[..., :3], rpy, jnp.clip(a[..., 6:7], 0.0, 1.0)], axis=-1)
        return target.reshape(c.target.shape).astype(jnp.float32), policy_carry

    def act(c: KeyframeCarry, states, rig, key):
        del rig  # the policy's observation is taken here, only when it is called
        pose = measure(states).reshape(-1, arms, 7)
        b = pose.shape[0]
        opening = pose[..., 6]
        target = c.target.reshape(b, arms, 7)
        grip_changes = jnp.any(jnp.abs(target[..., 6] - c.hold) > 1e-3, axis=-1)
        settled = jnp.all(jnp.abs(opening - c.opening) < gripper_tol, axis=-1)
        done = reached(target, pose) & (~grip_changes | (c.arrived & settled))
        need = c.fresh | done | (c.steps >= timeout)

        if strategy == "cond":
            new_target, new_policy = jax.lax.cond(
                jnp.any(need), lambda: targets_from_policy(c, states, pose, key), lambda: (c.target, c.policy))
        else:
            new_target, new_policy = targets_from_policy(c, states, pose, key)

        def pick(new, old):
            return jnp.where(need.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)

        previous_grip = jnp.where(c.fresh[:, None], opening, target[..., 6])
        hold = jnp.where(need[:, None], previous_grip, c.hold)
        target = pick(new_target, c.target).reshape(b, arms, 7)
        arrived = jnp.where(need, False, c.arrived) | reached(target, pose)
        grip = jnp.where(arrived[:, None], target[..., 6], hold)
        action = servo(pose[..., :3], pose[..., 3:6], target[..., :3], target[..., 3:6], jnp.clip(grip, 0.0, 1.0),
                       max_pos, max_rot).reshape(b, arms * 7)
        carry = KeyframeCarry(
            policy=jax.tree_util.tree_map(pick, new_policy, c.policy), target=target.reshape(b, arms * 7),
            hold=hold, steps=jnp.where(need, 0, c.steps) + 1, arrived=arrived, opening=opening,
            fresh=jnp.zeros_like(c.fresh), calls=c.calls + need.astype(jnp.int32))
        return action.astype(jnp.float32), carry

    return Controller(init=init, act=act, observes=False, actions_per_call=1, renders=False)


def keyframe_replay_controller(keyframe_states: jax.Array, keyframe_grippers: jax.Array,
                               measure: Callable[[Any], jax.Array]) -> Controller:
    """A stand-in keyframe policy that replays recorded keyframes (e.g. a scripted expert's, from
    a demonstration with the same reset keys): call i of environment b returns the keyframe
    action to ``keyframe_states[b, i]`` (the pose delta from the measured state, and
    ``keyframe_grippers[b, i]``); past the last keyframe it keeps returning the last one.

    keyframe_states: f32[B, K, A*7] (per arm xyz, rpy, gripper opening; the opening is unused);
    keyframe_grippers: f32[B, K, A] the gripper value of each keyframe (its command);
    measure: ``states -> f32[B, A*7]`` (``rig_measure(env)`` for the rig). The carry is the
    per-environment index i32[B]; use it inside ``keyframe_controller``.
    """
    keyframe_states = jnp.asarray(keyframe_states, jnp.float32)
    keyframe_grippers = jnp.asarray(keyframe_grippers, jnp.float32)
    b, k, width = keyframe_states.shape
    arms = width // 7

    def act(index, states, rig, key):
        del rig, key
        pose = measure(states).reshape(-1, arms, 7)
        i = jnp.minimum(index, k - 1)
        goal = jnp.take_along_axis(keyframe_states, i[:, None, None], axis=1)[:, 0].reshape(-1, arms, 7)
        grip = jnp.take_along_axis(keyframe_grippers, i[:, None, None], axis=1)[:, 0]
        delta = jnp.concatenate([goal[..., :3] - pose[..., :3], wrap_angle(goal[..., 3:6] - pose[..., 3:6]),
                                 grip[..., None]], axis=-1)
        return delta.reshape(-1, arms * 7), index + 1

    return Controller(init=lambda n: jnp.zeros((n,), jnp.int32), act=act, observes=False)
