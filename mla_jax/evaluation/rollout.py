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
``act(carry, states, rig_obs, key) -> (f32[B, A*7] environment actions, carry)``;
``mla_policy_controller`` builds one from a checkpoint's model (no carry), and
``expert_controller`` wraps a task's scripted expert (its phase machine is the carry), so the
harness itself can be tested against the experts' known success rates.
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
from mla_jax.sim.env import RigEnv, RigObservation, SimState
from mla_jax.types import Observation

from mla_jax.data.normalization import Bounds, normalize, unnormalize


@dataclasses.dataclass(frozen=True)
class Controller:
    """A batched closed-loop policy.

    init: ``batch_size -> carry`` (any pytree with leading axis B, or None);
    act: ``(carry, states, rig_obs, key) -> (f32[B, A*7] actions, carry)``, pure and jittable.
    observes: whether ``act`` reads ``rig_obs`` (when False, rendering is skipped).
    """

    init: Callable[[int], Any]
    act: Callable[[Any, SimState, Optional[RigObservation], jax.Array], tuple]
    observes: bool = True


@flax.struct.dataclass
class EpisodeOutcome:
    success: jax.Array  # bool[B] success at the end of the episode
    progress: jax.Array  # f32[B] progress at the end of the episode
    length: jax.Array  # i32[B] control steps until the first success (episode length if none)
    frames: Optional[jax.Array]  # u8[B, T, H, W, 3] main camera before each step (if recorded)
    tactile: Optional[jax.Array]  # f32[B, T, A, 12] (if recorded)


def _resize_intrinsics(k: jax.Array, from_hw: tuple[int, int], to_hw: tuple[int, int]) -> jax.Array:
    """Intrinsics for a resized image. ``mla_jax.geometry`` puts the pixel origin at the image's
    top-left corner, so image coordinates simply scale: u' = s_x u, v' = s_y v."""
    sy, sx = to_hw[0] / from_hw[0], to_hw[1] / from_hw[1]
    return jnp.diag(jnp.array([sx, sy, 1.0], jnp.float32)) @ k


def rig_to_model_observation(
    rig: RigObservation,
    text_tokens: jax.Array,
    text_mask: jax.Array,
    config: MLAConfig,
    state_bounds: Optional[Bounds],
    inputs: Optional[Sequence[str]] = None,
) -> Observation:
    """Batched rig observation (leading axis B) -> the model's ``Observation``.

    Mirrors the data pipeline's treatment of the rig's RLDS steps: image / 255 resized to the
    model's size (intrinsics rescaled with it), the 1024-point cloud reduced by FPS to the
    model's ``num_points``, state normalized by the dataset's state bounds (gripper kept),
    tactile in newtons as stored. text_tokens: i32[B, L], text_mask: bool[B, L].
    ``inputs``: the modalities the policy was trained on (its training config's ``inputs``;
    None: all of ``config.modalities``); the others are zeroed and masked exactly as in
    training (``Observation.keep_only``), so a policy trained without tactile never sees it.
    """
    b, h, w, _ = rig.image.shape
    size = config.image_size
    image = rig.image.astype(jnp.float32) / 255.0
    intrinsics = rig.intrinsics
    if (h, w) != (size, size):
        image = jax.image.resize(image, (b, size, size, 3), "bilinear")
        intrinsics = jax.vmap(lambda k: _resize_intrinsics(k, (h, w), (size, size)))(intrinsics)
    cloud = rig.point_cloud
    if cloud.shape[1] != config.num_points:
        idx = farthest_point_sample(cloud, config.num_points)
        cloud = gather_points(cloud, idx)
    state = rig.state if state_bounds is None else normalize(rig.state, state_bounds)
    present = lambda name: jnp.full((b,), name in config.modalities, bool)
    obs = Observation(
        image=image,
        point_cloud=cloud,
        tactile=rig.tactile,
        state=state,
        text_tokens=text_tokens,
        text_mask=text_mask,
        intrinsics=intrinsics,
        extrinsics=rig.extrinsics,
        fingertip_pos=rig.fingertip_pos,
        image_present=present("image"),
        point_cloud_present=present("point_cloud") & (rig.num_valid_points > 0),
        tactile_present=present("tactile"),
        state_present=present("state"),
    )
    return obs if inputs is None else obs.keep_only(tuple(inputs))


@dataclasses.dataclass(frozen=True)
class PolicyBundle:
    """What the evaluator needs from a checkpoint."""

    config: MLAConfig
    params: dict
    action_bounds: Optional[Bounds]
    state_bounds: Optional[Bounds]
    tokenizer: object  # mla_jax.tokenizers.TextTokenizer
    inputs: Optional[tuple] = None  # modalities it was trained on (None: all of config.modalities)


def mla_policy_controller(bundle: PolicyBundle, instruction: str, batch_size: Optional[int] = None,
                          num_steps: int = 4) -> Controller:
    """The MLA policy as a Controller: tokenize once, then per step KV-cached DDIM -> first action.

    The instruction's ids are broadcast to whatever batch the controller is called with;
    ``batch_size`` is accepted for symmetry with other controllers and not needed.
    """
    del batch_size
    cfg = bundle.config
    # truncate as the training pipeline does (DataConfig.truncate_text), so the model sees the same ids
    tokens, mask = bundle.tokenizer.batch_encode([instruction], cfg.max_text_len, truncate=True)
    tokens, mask = jnp.asarray(tokens, jnp.int32), jnp.asarray(mask, bool)
    model = MLAPolicy(cfg)

    def act(carry, states: SimState, rig: RigObservation, key: jax.Array):
        del states
        b = rig.image.shape[0]
        obs = rig_to_model_observation(rig, jnp.broadcast_to(tokens, (b,) + tokens.shape[1:]),
                                       jnp.broadcast_to(mask, (b,) + mask.shape[1:]), cfg, bundle.state_bounds,
                                       bundle.inputs)
        normalized = sample_actions(model, bundle.params, obs, key, num_steps=num_steps)[:, 0]
        if bundle.action_bounds is not None:
            normalized = unnormalize(normalized, bundle.action_bounds)
        return normalized, carry

    return Controller(init=lambda b: None, act=act, observes=True)


def expert_controller(env: RigEnv) -> Controller:
    """The task's scripted expert (privileged state, no rendering needed) as a Controller."""
    from mla_jax.sim.experts import initial_expert_state, make_expert

    expert = make_expert(env)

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


def make_fused_evaluation(env: RigEnv, controller: Controller, num_steps: Optional[int] = None, *,
                          record: bool = False):
    """A jitted ``(keys [B] PRNG keys, policy_key) -> EpisodeOutcome`` for B environments."""
    horizon = num_steps or env.episode_length
    render = controller.observes or record

    def body(carry, _):
        states, policy_carry, key = carry
        key, sub = jax.random.split(key)
        rig = jax.vmap(env.observe)(states) if render else None
        actions, policy_carry = controller.act(policy_carry, states, rig, sub)
        nxt = jax.vmap(env.step)(states, actions)
        out = (jax.vmap(env.success)(nxt), jax.vmap(env.progress)(nxt))
        if record:
            out = out + (rig.image, rig.tactile)
        return (nxt, policy_carry, key), out

    @jax.jit
    def run(keys: jax.Array, policy_key: jax.Array) -> EpisodeOutcome:
        states = jax.vmap(env.reset)(keys)
        carry0 = (states, controller.init(keys.shape[0]), policy_key)
        (final, _, _), outs = jax.lax.scan(body, carry0, None, length=horizon)
        succ = jnp.swapaxes(outs[0], 0, 1)
        frames = tactile = None
        if record:
            frames, tactile = (jnp.swapaxes(x, 0, 1) for x in outs[2:])
        return EpisodeOutcome(
            success=jax.vmap(env.success)(final),
            progress=jax.vmap(env.progress)(final),
            length=_first_success_length(succ),
            frames=frames,
            tactile=tactile,
        )

    return run


def make_python_loop(env: RigEnv, controller: Controller, num_steps: Optional[int] = None):
    """A ``(keys, policy_key) -> EpisodeOutcome`` that drives episodes from Python: one environment
    and one control step at a time.

    Each piece (reset, observe, policy, step) is jitted on its own, once, as a robot's control
    loop would call a policy; nothing is fused across steps or environments. Policy keys are
    split as in the fused program, so a deterministic controller (a scripted expert) gives
    identical outcomes; a sampling policy draws its noise per environment here.
    """
    horizon = num_steps or env.episode_length
    add_axis = lambda tree: jax.tree_util.tree_map(lambda x: x[None], tree)
    reset = jax.jit(env.reset)
    observe = jax.jit(lambda s: add_axis(env.observe(s))) if controller.observes else (lambda s: None)
    act = jax.jit(lambda c, s, o, k: controller.act(c, add_axis(s), o, k))
    step = jax.jit(lambda s, a: env.step(s, a[0]))
    success, progress = jax.jit(env.success), jax.jit(env.progress)
    split = jax.jit(jax.random.split)

    def run(keys: jax.Array, policy_key: jax.Array) -> EpisodeOutcome:
        results = {"success": [], "progress": [], "length": []}
        for i in range(keys.shape[0]):
            state, carry, key, first = reset(keys[i]), controller.init(1), policy_key, horizon
            for t in range(horizon):
                key, sub = split(key)
                action, carry = act(carry, state, observe(state), sub)
                state = step(state, action)
                if first == horizon and bool(success(state)):
                    first = t + 1
            results["success"].append(bool(success(state)))
            results["progress"].append(float(progress(state)))
            results["length"].append(first)
        return EpisodeOutcome(
            success=np.array(results["success"]),
            progress=np.array(results["progress"], np.float32),
            length=np.array(results["length"], np.int32),
            frames=None,
            tactile=None,
        )

    return run


def run_python_loop(env: RigEnv, controller: Controller, keys: jax.Array, policy_key: jax.Array,
                    num_steps: Optional[int] = None) -> EpisodeOutcome:
    """``make_python_loop(env, controller, num_steps)(keys, policy_key)`` (compiles on each call)."""
    return make_python_loop(env, controller, num_steps)(keys, policy_key)
