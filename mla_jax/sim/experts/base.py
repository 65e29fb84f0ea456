"""Scripted experts for the rig's tasks: finite-state machines in arrays, on privileged state.

An expert is a pure function ``act(expert_state, sim_state) -> (action, expert_state)`` that
reads the simulator's ground truth (object poses from ``mjx.Data``, the task's event flags
from ``SimState.info``, the fingertip tactile readings) and emits the rig's end-effector action
(per arm: delta xyz, delta Euler rpy, gripper in [0, 1]; see ``mla_jax.sim.control``). Its
memory is an ``ExpertState`` of fixed-shape arrays (the phase index, steps spent in the phase,
and a few task-specific scalars), so it runs inside the jitted ``lax.scan`` of a rollout and
under ``vmap``: every phase's target is computed each step and the current one is selected by
index, with no Python branching on values.

Each phase is a waypoint (target tcp position and heading, gripper command, speed limit) plus
an exit rule (position reached, a timer, or a force event); the last phase is ``done`` (hold
still), which ends a demonstration.

``make_expert_rollout`` runs an expert in a batch of environments (``scan`` over control steps of a
``vmap`` over environments) and returns the trajectory with observations, actions and the
expert's phases.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Optional

import flax.struct
import jax
import jax.numpy as jnp

from mla_jax.sim import control
from mla_jax.sim.env import RigEnv, RigObservation, SimState, make_batched_rollout
from mla_jax.sim.scene import ArmInfo

MEMORY_SIZE = 6


@flax.struct.dataclass
class ExpertState:
    phase: jax.Array  # i32[] current phase
    timer: jax.Array  # i32[] control steps spent in the phase
    memory: jax.Array  # f32[MEMORY_SIZE] task-specific scalars (e.g. a force ramp)


def initial_expert_state() -> ExpertState:
    return ExpertState(
        phase=jnp.zeros((), jnp.int32), timer=jnp.zeros((), jnp.int32), memory=jnp.zeros((MEMORY_SIZE,), jnp.float32)
    )


@dataclasses.dataclass(frozen=True)
class Expert:
    """A task's scripted expert bound to one environment.

    act: ``(ExpertState, SimState) -> (f32[A*7] action, ExpertState)``; pure and jittable.
    num_phases: the ``done`` phase is ``num_phases - 1``.
    phase_names: for logs and reports.
    resume: ``SimState -> ExpertState``, the phase to take over an episode in from whatever state
      something else (a policy) left it in (``mla_jax.sim.takeover``); pure and jittable. None:
      the first phase, which is right while the task's objects are untouched (a held object is
      let go there and grasped again).
    """

    act: Callable[[ExpertState, SimState], tuple]
    num_phases: int
    phase_names: tuple
    resume: Optional[Callable[[SimState], ExpertState]] = None

    def resume_state(self, sim: SimState) -> ExpertState:
        """The expert state to take over ``sim`` in (``resume``, or the first phase)."""
        return initial_expert_state() if self.resume is None else self.resume(sim)

    @property
    def done_phase(self) -> int:
        return self.num_phases - 1


wrap_angle = control.wrap_angle  # angle(s) wrapped to [-pi, pi)


# The touch-blind variants of the hidden-physics tasks' experts, by how they replace the force
# rule: "depth" holds the depth that is right for the nominal episode (from the exact poses);
# "offset" lowers until the contact is seen and then commands a fixed step for a fixed count of
# steps (with actions on the measured pose, a step loads the press through the arm's give whatever
# the stiffness; see mla_jax.sim.control).
BLIND_RULES = ("depth", "offset")


def blind_rule(blind: bool | str) -> Optional[str]:
    """``make_expert``'s ``blind`` argument as a rule name: None (the touch expert), "depth"
    (also ``True``) or "offset"."""
    if blind is False or blind is None:
        return None
    rule = "depth" if blind is True else blind
    if rule not in BLIND_RULES:
        raise ValueError(f"blind={blind!r}: a touch-blind expert's rule is one of {BLIND_RULES} (or True for 'depth')")
    return rule


def wrap_half(x: jax.Array) -> jax.Array:
    """Heading of a body with 2-fold symmetry (a rectangular handle) wrapped to [-pi/2, pi/2)."""
    return (x + jnp.pi / 2) % jnp.pi - jnp.pi / 2


def tcp(sim: SimState, arm: ArmInfo) -> tuple:
    """The arm's end-effector position f32[3] and Euler rpy f32[3]."""
    pos, mat = control.tcp_pose(sim.data, arm)
    return pos, control.mat_to_euler_xyz(mat)


PINCH_REACH = 0.02  # the tcp (between the pads) within this of the held point (metres) ...
PINCH_FORCE = 0.2  # ... and both pads pressing with this normal force (newtons): the object is pinched


def weaker_pad(sim: SimState, arm_index: int = 0) -> jax.Array:
    """The smaller of arm ``arm_index``'s two pad normal forces (N; tactile values 0 and 6 of the
    arm: left and right pad): the force both pads press with at least. -> f32[]"""
    return jnp.minimum(sim.tactile[arm_index, 0], sim.tactile[arm_index, 6])


def pinched(sim: SimState, arm: ArmInfo, point: jax.Array, arm_index: int = 0) -> jax.Array:
    """Whether arm ``arm_index`` (``arm`` its ids) holds an object at ``point`` f32[3] between its
    pads: the tcp within ``PINCH_REACH`` of it and each pad's normal force over ``PINCH_FORCE``
    (:func:`weaker_pad`). Resume rules use it to carry on with a grasp a policy made instead of
    letting go. -> bool[]"""
    pos, _ = tcp(sim, arm)
    return (jnp.linalg.norm(pos - point) < PINCH_REACH) & (weaker_pad(sim, arm_index) > PINCH_FORCE)


def felt_press(sim: SimState, held_weight: float, arm_index: int = 0) -> jax.Array:
    """The push (N) on an object held by arm ``arm_index`` from below, as its pads feel it: the
    object's weight ``held_weight`` less the two pads' shear along the fingertips (tactile values
    4 and 10 of the arm: F_t1 of the left and right pad), which carry the weight while it hangs and
    the push less the weight once it presses on something. -> f32[]"""
    return held_weight - sim.tactile[arm_index, 4] - sim.tactile[arm_index, 10]


def move_action(pos, rpy, target_pos, target_rpy, grip, max_step, max_rot=0.15) -> jax.Array:
    """One arm's action towards a target pose, at most ``max_step`` metres and ``max_rot`` rad.

    pos, rpy, target_pos, target_rpy: f32[3]; grip, max_step: f32[] -> f32[7]
    """
    dp = target_pos - pos
    norm = jnp.linalg.norm(dp)
    dp = dp * jnp.minimum(1.0, max_step / jnp.maximum(norm, 1e-9))
    drpy = jnp.clip(wrap_angle(target_rpy - rpy), -max_rot, max_rot)
    return jnp.concatenate([dp, drpy, jnp.reshape(grip, (1,))]).astype(jnp.float32)


def wrap_quarter(x: jax.Array) -> jax.Array:
    """Heading of a body with 4-fold symmetry (a square box) wrapped to [-pi/4, pi/4)."""
    q = jnp.pi / 2
    return (x + q / 2) % q - q / 2


def select(phase: jax.Array, table: jax.Array) -> jax.Array:
    """Row ``phase`` of a per-phase table f32[K, ...] (clamped to the last row)."""
    return table[jnp.clip(phase, 0, table.shape[0] - 1)]


def advance(es: ExpertState, exit_now: jax.Array, memory: Optional[jax.Array] = None) -> ExpertState:
    """Moves to the next phase when ``exit_now`` (bool[]) and counts the timer."""
    phase = es.phase + exit_now.astype(jnp.int32)
    timer = jnp.where(exit_now, 0, es.timer + 1)
    return ExpertState(phase=phase, timer=timer, memory=es.memory if memory is None else memory)


# ------------------------------------------------------------------------------------------
@flax.struct.dataclass
class ExpertTrajectory:
    observation: Optional[RigObservation]  # fields [B, T, ...] (None without observations)
    action: jax.Array  # f32[B, T, A*7] the (clipped) action applied at each step
    phase: jax.Array  # i32[B, T] expert phase when the action was chosen
    success: jax.Array  # bool[B, T] task success after each step
    progress: jax.Array  # f32[B, T]
    info: dict  # the task's event arrays after each step, [B, T, ...]
    tactile: jax.Array  # f32[B, T, A, 12] noise-free tactile after each step


@dataclasses.dataclass(frozen=True)
class ActionNoise:
    """Noise on the actions an expert *executes* while its clean actions are recorded (DART,
    Laskey et al. 2017): the demonstrations then visit states a little off the expert's own path
    and show how the expert recovers from them, which a cloned policy needs once its own small
    errors push it there. ``pos``: metres (per axis, per control step), ``rot``: radians (per
    Euler angle); the gripper command is never perturbed. Zero: none.

    With action chunks this is not free: the recorded actions after step t react to noise drawn
    after t, which the policy cannot foresee, so a chunk target carries that noise. On
    press_stamp's privileged rung (tiny preset, batch 64, 10k steps) 300 such demonstrations at
    (2 mm, 0.01 rad) ended at a diffusion loss of 0.017 (0.0009 on 100 clean ones) and scored
    24 / 50 against the clean data's 32 / 50 (README, "The full rung"); the rig's scripts keep it off."""

    pos: float = 0.0
    rot: float = 0.0

    def __post_init__(self):
        if not (self.pos >= 0 and self.rot >= 0):
            raise ValueError(f"ActionNoise needs pos >= 0 and rot >= 0, got pos={self.pos!r}, rot={self.rot!r}")

    @property
    def active(self) -> bool:
        return self.pos > 0 or self.rot > 0

    def sample(self, key: jax.Array, num_arms: int) -> jax.Array:
        """f32[7 * num_arms]: per arm 3 position, 3 rotation, 0 for the gripper."""
        z = jax.random.normal(key, (num_arms, 7))
        scale = jnp.array([self.pos] * 3 + [self.rot] * 3 + [0.0], jnp.float32)
        return (z * scale).reshape(-1)


# the noise stream of an episode: its reset key folded with this (the reset itself uses the key)
_NOISE_STREAM = 0xDA27


def make_expert_rollout(env: RigEnv, expert: Expert, num_steps: int, *, observe: bool = True,
                        render: bool = True, devices=None, action_noise: Optional[ActionNoise] = None):
    """A compiled ``keys f32[B] -> (final SimState, ExpertTrajectory)`` running the expert, the
    environments split over ``devices`` (default: the host's CPU devices; :mod:`mla_jax.sim.batching`).

    Observations (if ``observe``) are taken before each step, so ``observation[t]`` is
    what the robot saw when ``action[t]`` was applied and ``phase[t]`` the phase that chose it.
    ``render=False`` skips the cameras (``RigEnv.observe(render=False)``: image, depth and
    point cloud are zeros) and keeps the proprioceptive and tactile fields: a cheap way to
    record the per-step state, tactile, action and phase of demonstrations (e.g. to check a
    keyframe rule against the expert's phase changes). ``action_noise``: the executed actions
    are the recorded ones plus this noise (:class:`ActionNoise`), drawn from each episode's reset
    key, so an episode is reproducible from its key. One ``scan`` over control steps of a
    ``vmap`` over environments.
    """
    noise = action_noise if action_noise is not None and action_noise.active else None

    def clip(action):
        return control.clip_actions(action, env.num_arms)

    def init_one(key):
        return env.reset(key), initial_expert_state(), jax.random.fold_in(key, _NOISE_STREAM)

    def step_one(carry, t):
        sim, es, noise_key = carry
        obs = env.observe(sim, render=render) if observe else None
        action, es_next = expert.act(es, sim)
        action = clip(action)
        executed = action if noise is None else clip(action + noise.sample(jax.random.fold_in(noise_key, t),
                                                                           env.num_arms))
        nxt = env.step(sim, executed)
        out = ExpertTrajectory(observation=obs, action=action, phase=es.phase, success=env.success(nxt),
                               progress=env.progress(nxt), info=nxt.info, tactile=nxt.tactile)
        return (nxt, es_next, noise_key), out

    rollout = make_batched_rollout(init_one, step_one, num_steps, devices=devices)

    def run(keys):
        (final, _, _), traj = rollout(keys)
        return final, traj

    return run


def episode_cut(phase, success, done_phase: int) -> tuple[int, bool]:
    """Where one expert episode ends and whether it counts: ``(end, ok)`` for its ``phase`` i[T]
    and ``success`` bool[T] (numpy). It ends at the first step in the ``done`` phase (that step,
    whose action holds still, is the last one kept) or at the horizon; it is ok when the done
    phase was reached with the task succeeded at that step."""
    import numpy as np

    reached = np.nonzero(phase == done_phase)[0]
    end = int(reached[0]) + 1 if reached.size else len(phase)
    return end, bool(reached.size and success[end - 1])


def expert_episodes(traj: ExpertTrajectory, done_phase: int, *, successful_only: bool = True) -> list:
    """Host-side numpy episodes of a batched ``ExpertTrajectory`` recorded with observations
    (``make_expert_rollout(..., observe=True)``, rendered or not), cut as ``make_demos`` cuts
    demonstrations: at the first step in the ``done`` phase (kept) or at the horizon.

    Each episode is a dict of arrays with a leading T axis in the RLDS step convention (frame
    t's observation was taken before action t): ``state`` f32[T, A*7], ``tactile`` f32[T, A, 12],
    ``joint_vel`` f32[T, A*7] (the arm joints, as ``standardize_rig`` keeps them), ``action``
    f32[T, A*7], ``phase`` i32[T] (the phase that chose action t), ``success`` bool. With
    ``successful_only`` (the default) episodes that did not reach ``done`` with success are left out.
    """
    import numpy as np

    if traj.observation is None:
        raise ValueError("expert_episodes needs a trajectory recorded with observe=True")
    phase = np.asarray(traj.phase)
    success = np.asarray(traj.success)
    state = np.asarray(traj.observation.state)
    tactile = np.asarray(traj.observation.tactile)
    joint_vel = np.asarray(traj.observation.joint_vel)
    action = np.asarray(traj.action)
    b = phase.shape[0]
    arms = state.shape[-1] // 7
    out = []
    for i in range(b):
        end, ok = episode_cut(phase[i], success[i], done_phase)
        if successful_only and not ok:
            continue
        out.append({
            "state": state[i, :end], "tactile": tactile[i, :end], "action": action[i, :end],
            "joint_vel": joint_vel[i, :end].reshape(end, arms, -1)[:, :, :7].reshape(end, arms * 7),
            "phase": phase[i, :end], "success": ok,
        })
    return out
