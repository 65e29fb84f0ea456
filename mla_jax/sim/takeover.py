"""Recovery demonstrations from a policy's own states: expert takeover (DAgger's data aggregation).

    python -m mla_jax.sim.takeover --checkpoint RUN/train --task press_stamp --episodes 100 --out DIR
        [--takeover 4 60 --batch 16 --seed 0]

Every ``make_demos`` demonstration is the expert's own error-free path; once a cloned policy's
small errors take it off that path it is in states no demonstration shows, and its errors
compound there. Here a trained policy drives each episode for its first ``t0`` control steps
(``t0`` drawn per episode from ``--takeover MIN MAX``), then the task's scripted expert takes
over from whatever state the policy left (``Expert.resume`` picks its phase: a held object is
carried on, anything else starts the grasp again) and finishes the episode. The frames from
``t0`` on, with the expert's actions, are written as an RLDS dataset
``DIR/mla_rig_<task>_takeover/1.0.0``, to be trained on together with the original
demonstrations: the states are the policy's, the labels the expert's (DAgger, Ross et al.
2011, with the scripted expert as the supervisor; the takeover form of HG-DAgger, Kelly et
al. 2019).

Unlike DART's noisy executions (``experts.ActionNoise``), every action recorded after the
takeover is the expert's noise-free closed loop, so an action chunk cut from them is what the
expert would do from that frame: the chunk targets carry no unforeseeable noise.

The dataset's metadata records the checkpoint, the takeover range and each episode's takeover
step; episode ``seed`` is the reset seed the policy's episode started from, as in ``make_demos``
(the takeover frame itself depends on the policy's samples too).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np

from mla_jax.errors import report_user_errors

_DATASET_SUFFIX = "_takeover"


def dataset_name(task_name: str) -> str:
    """``mla_rig_<task>_takeover``: a name of its own, so its statistics entry does not collide
    with the demonstrations' (train on both with one ``statistics_file``, ``write_shared_statistics``)."""
    from mla_jax.sim import rlds_writer

    return rlds_writer.dataset_name(task_name) + _DATASET_SUFFIX


def make_takeover_rollout(env, policy, expert, num_steps: int, *, devices=None):
    """A compiled ``(keys [B], takeover i32[B], policy_key) -> dict of [B, T, ...]`` arrays.

    Environment b is driven by ``policy`` (an ``evaluation.rollout.Controller``, called every k
    control steps with its k actions executed in between, as the evaluator runs it) for its
    first ``takeover[b]`` steps and by ``expert`` from then on, starting in
    ``expert.resume_state`` of the state it takes over. Every step is rendered and returned:
    ``observation`` (a ``RigObservation`` of [B, T, ...] fields, taken before the step),
    ``action`` f32[B, T, A*7] (the one executed; the expert's clipped action from the takeover
    on), ``phase`` i32[B, T] (the expert's phase choosing it, -1 while the policy drives),
    ``success`` bool[B, T] after each step. The policy stops being called once every
    environment of a device's share has been taken over.
    """
    import jax
    import jax.numpy as jnp

    from mla_jax.evaluation.rollout import call_keys
    from mla_jax.sim import batching, control
    from mla_jax.sim.experts import initial_expert_state

    k = policy.actions_per_call
    width = 7 * env.num_arms

    def clip(action):  # f32[A*7]: what the rig executes
        return control.clip_actions(action, env.num_arms)

    def pick(mask, new, old):  # per-environment select over pytrees with leading axis B
        return jax.tree.map(lambda a, b: jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b), new, old)

    def episodes(keys, takeover, env_keys):
        b = keys.shape[0]
        states = jax.vmap(env.reset)(keys)
        es0 = jax.vmap(lambda _: initial_expert_state())(jnp.arange(b))
        carry0 = (states, es0, jnp.zeros((b, k, width), jnp.float32), policy.init(b))

        def step(carry, t):
            states, es, chunk, policy_carry = carry
            rig = jax.vmap(env.observe)(states)

            def call(_):
                new, new_carry = policy.chunk(policy_carry, states, rig if policy.observes else None,
                                              call_keys(env_keys, t // k))
                return new.astype(jnp.float32), new_carry

            chunk, policy_carry = jax.lax.cond((t % k == 0) & jnp.any(t < takeover), call,
                                               lambda _: (chunk, policy_carry), None)
            es = pick(t == takeover, jax.vmap(expert.resume_state)(states), es)
            expert_action, es_next = jax.vmap(expert.act)(es, states)
            expert_on = t >= takeover
            action = jnp.where(expert_on[:, None], jax.vmap(clip)(expert_action), chunk[:, t % k])
            nxt = jax.vmap(env.step)(states, action)
            out = {"observation": rig, "action": action, "phase": jnp.where(expert_on, es.phase, -1),
                   "success": jax.vmap(env.success)(nxt)}
            return (nxt, pick(expert_on, es_next, es), chunk, policy_carry), out

        _, outs = jax.lax.scan(step, carry0, jnp.arange(num_steps))
        return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), outs)  # [T, B] -> [B, T]

    split = batching.shard_envs(episodes, 3, devices=devices)

    def run(keys, takeover, policy_key):
        return split(keys, jnp.asarray(takeover, jnp.int32), jax.random.split(policy_key, keys.shape[0]))

    return run


def cut_takeover_episode(phase: np.ndarray, success: np.ndarray, takeover: int, done_phase: int):
    """``(start, end)`` of the expert's part of one episode (numpy ``phase`` i[T], ``success``
    bool[T]), or None when it does not count: the policy had already succeeded before the
    takeover, the takeover is at or past the horizon, or the expert did not finish with
    success. The frames kept are ``start = takeover`` up to and including the first step in the
    ``done`` phase (``experts.base.episode_cut``)."""
    from mla_jax.sim.experts.base import episode_cut

    if takeover >= len(phase) or (takeover > 0 and success[takeover - 1]):
        return None
    end, ok = episode_cut(phase[takeover:], success[takeover:], done_phase)
    return (takeover, takeover + end) if ok else None


def write_shared_statistics(checkpoint, task_name: str, out_file) -> Path:
    """A statistics file (``config.data.statistics_file``) giving the takeover dataset the
    checkpoint's normalization of ``task_name``'s demonstrations, so both datasets of a
    fine-tuning run (and the checkpoint's evaluation) share one action and state scale."""
    from mla_jax.data.normalization import save_stats
    from mla_jax.sim import rlds_writer
    from mla_jax.training.checkpoints import CheckpointError, load_policy_checkpoint

    stats = dict(load_policy_checkpoint(checkpoint).statistics or {})
    name = rlds_writer.dataset_name(task_name)
    if name not in stats:
        raise CheckpointError(f"{checkpoint}: its statistics have no entry {name!r} (it has {sorted(stats)})")
    out = Path(out_file)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_stats(out, {name: stats[name], dataset_name(task_name): stats[name]})
    return out


def generate_takeover_demos(checkpoint, task_name: str, num_episodes: int, out_dir, *,
                            takeover_range: tuple[int, int] = (4, 60), batch_size: int = 16, seed: int = 0,
                            max_attempts: Optional[int] = None, overwrite: bool = False, progress: bool = True,
                            ema: bool = True, execute_steps: Optional[int] = None,
                            noise_scale: Optional[float] = None) -> dict:
    """Runs policy-then-expert episodes until ``num_episodes`` expert completions (or
    ``max_attempts`` episodes) and writes them. Returns a summary dict (``path``,
    ``num_episodes``, ``num_attempted``, ``num_failed``, ``num_policy_done``, ``seconds``)."""
    import mla_jax  # noqa: F401  (XLA flags before jax)
    import jax

    from mla_jax.errors import ConfigError
    from mla_jax.evaluation import rollout
    from mla_jax.evaluation.bundle import load_policy_bundle
    from mla_jax.sim import env as env_lib, experts, rlds_writer
    from mla_jax.sim.make_demos import (SEED_STRIDE, collect_episodes, demo_episode, episode_seeds,
                                        observation_arrays)
    from mla_jax.sim.tasks import get_task
    from mla_jax.training.checkpoints import CheckpointMismatchError

    lo, hi = takeover_range
    if not 0 <= lo <= hi:
        raise ValueError(f"takeover_range must be 0 <= MIN <= MAX, got {takeover_range}")
    if num_episodes <= 0 or batch_size <= 0:
        raise ValueError(f"num_episodes and batch_size must be positive, got {num_episodes}, {batch_size}")
    task = get_task(task_name)
    bundle = load_policy_bundle(checkpoint, task=task_name, ema=ema)
    wrist = "wrist_image" in bundle.config.modalities
    env = env_lib.make_env(task, wrist_camera=True if wrist else None)
    if bundle.config.num_arms != env.num_arms:
        raise CheckpointMismatchError(f"{checkpoint}: the model has num_arms={bundle.config.num_arms}, "
                                      f"task {task_name!r} has {env.num_arms}")
    if bundle.action_source == "keyframe":
        raise ConfigError(f"{checkpoint} predicts keyframes; takeover drives chunks of per-step actions "
                          "(a policy trained with data.action_source=recorded)")
    policy = rollout.mla_policy_controller(bundle, env.instruction, batch_size, execute_steps=execute_steps,
                                           noise_scale=noise_scale)
    expert = experts.make_expert(env)
    # the expert gets a whole episode's time after the latest takeover (it may start the task over)
    run = make_takeover_rollout(env, policy, expert, hi + task.episode_length)
    max_attempts = max_attempts if max_attempts is not None else 3 * num_episodes + 2 * batch_size
    counts = {"attempted": 0, "failed": 0, "policy_done": 0, "kept": 0}
    takeovers: list = []
    cam = env.scene.main_camera
    t_start = time.time()

    def run_batch(start: int) -> list:
        seeds = episode_seeds(seed, start, batch_size)
        draw = jax.random.fold_in(jax.random.PRNGKey(seed), 7_000_000 + start)
        takeover = np.asarray(jax.random.randint(draw, (batch_size,), lo, hi + 1))
        out = jax.device_get(run(jax.vmap(jax.random.PRNGKey)(seeds), takeover, jax.random.fold_in(draw, 1)))
        obs = observation_arrays(out["observation"], wrist=wrist)
        batch = []
        for i in range(batch_size):
            t0 = int(takeover[i])
            if t0 > 0 and out["success"][i, t0 - 1]:
                counts["policy_done"] += 1  # neither kept nor failed
                continue
            span = cut_takeover_episode(out["phase"][i], out["success"][i], t0, expert.done_phase)
            if span is not None:
                takeovers.append(t0)
            batch.append(None if span is None else demo_episode(obs, out["action"], i, *span, task, seeds[i]))
        return batch

    path = rlds_writer.write_rlds_dataset(
        collect_episodes(run_batch, num_episodes, batch_size, max_attempts, counts, desc=f"takeover {task_name}",
                         progress=progress,
                         none_kept=lambda n: f"task {task_name!r}: the expert completed none of {n} takeovers"),
        out_dir, dataset_name(task_name), image_hw=(cam.height, cam.width), num_arms=task.num_arms,
        num_points=env.num_points, num_objects=env.num_objects, overwrite=overwrite,
        description=(f"Expert takeovers of a policy's episodes of the MLA rig task {task_name!r}: "
                     f"{task.instruction}. The frames after the takeover, with the scripted expert's actions."),
        final_metadata=lambda: {"episodes_attempted": counts["attempted"], "takeovers_failed": counts["failed"],
                                "policy_succeeded_before_takeover": counts["policy_done"],
                                "takeover_steps": takeovers[:counts["kept"]]},  # the kept episodes' (the first ones)
        task=task_name, instruction=task.instruction, control_dt=env.control_dt,
        physics_timestep=env.scene.physics.timestep, camera=cam.name, run_seed=seed, seed_stride=SEED_STRIDE,
        takeover_policy=str(checkpoint), takeover_range=[lo, hi], action_noise={"pos": 0.0, "rot": 0.0},
    )
    return {"path": str(path), "num_episodes": counts["kept"], "num_attempted": counts["attempted"],
            "num_failed": counts["failed"], "num_policy_done": counts["policy_done"], "seconds": time.time() - t_start}


@report_user_errors
def main(argv=None) -> int:
    from mla_jax.sim.tasks import TASK_NAMES

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, required=True, help="a run's workdir or checkpoint step dir")
    parser.add_argument("--task", required=True, choices=TASK_NAMES)
    parser.add_argument("--episodes", type=int, required=True, help="expert completions to write")
    parser.add_argument("--out", type=Path, required=True, help="dataset root (OUT/mla_rig_<task>_takeover/1.0.0)")
    parser.add_argument("--takeover", type=int, nargs=2, default=(4, 60), metavar=("MIN", "MAX"),
                        help="the control step the expert takes over at, drawn uniformly per episode")
    parser.add_argument("--batch", type=int, default=16, help="environments per jitted rollout")
    parser.add_argument("--seed", type=int, default=0, help="reset seeds seed * 1e6 + i (use one no demo used)")
    parser.add_argument("--max-attempts", type=int, default=None, help="stop after this many episodes (default 3N + 2B)")
    parser.add_argument("--execute-steps", type=int, default=None, help="policy actions executed per call "
                        "(default: the checkpoint's)")
    parser.add_argument("--noise-scale", type=float, default=None, help="the policy's initial diffusion noise "
                        "scale in [0, 1] (default: the checkpoint's eval.noise_scale)")
    parser.add_argument("--statistics-out", type=Path, default=None,
                        help="also write a statistics file giving both datasets the checkpoint's normalization "
                             "(for --config.data.statistics_file)")
    parser.add_argument("--no-ema", action="store_true", help="run the raw weights, not their moving average")
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    from mla_jax.compile_cache import enable_compile_cache

    enable_compile_cache()
    summary = generate_takeover_demos(
        args.checkpoint, args.task, args.episodes, args.out, takeover_range=tuple(args.takeover),
        batch_size=args.batch, seed=args.seed, max_attempts=args.max_attempts, overwrite=args.overwrite,
        progress=not args.no_progress, ema=not args.no_ema, execute_steps=args.execute_steps,
        noise_scale=args.noise_scale)
    if args.statistics_out is not None:
        print(f"statistics: {write_shared_statistics(args.checkpoint, args.task, args.statistics_out)}")
    print(f"wrote {summary['num_episodes']} episodes to {summary['path']} ({summary['num_failed']} takeovers failed, "
          f"{summary['num_policy_done']} episodes the policy had finished, of {summary['num_attempted']}; "
          f"{summary['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
