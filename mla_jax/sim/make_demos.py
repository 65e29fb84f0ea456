"""Scripted demonstrations of a rig task, written as an RLDS dataset (or LeRobot v3.0).

    python -m mla_jax.sim.make_demos --task press_stamp --episodes 100 --out DIR [--batch 16 --seed 0]
        [--format lerobot]

Runs the task's scripted expert (``mla_jax.sim.experts``) in batches of environments with one
jitted rollout (``scan`` over control steps of a ``vmap`` over environments, rendering every
step), keeps the successful episodes, truncated where the expert reached its ``done`` phase,
drops and counts the failures, and writes ``DIR/mla_rig_<task>/1.0.0`` with
``mla_jax.sim.rlds_writer`` (``--format lerobot``: ``DIR/mla_rig_<task>/lerobot`` with
``mla_jax.data.lerobot_writer``, the same episodes). Episode ``i`` of the run uses the reset key
``PRNGKey(seed * 1_000_000 + i)``; that integer is stored as the episode's ``seed``, so any
demonstration can be regenerated on its own.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Callable, Iterator, Optional

import numpy as np

from mla_jax.errors import report_user_errors

_OBS_KEYS = (
    "image", "wrist_image", "depth", "point_cloud", "tactile", "state",
    "joint_pos", "joint_vel", "fingertip_pos", "intrinsics", "extrinsics", "object_pose",
)
SEED_STRIDE = 1_000_000
FORMATS = ("rlds", "lerobot")  # --format: the writer (rlds_writer / data.lerobot_writer), same episodes


def episode_seeds(seed: int, start: int, count: int) -> np.ndarray:
    """The integer reset seeds of episodes ``start .. start + count - 1`` of run ``seed``. -> i64[count]"""
    return seed * SEED_STRIDE + np.arange(start, start + count, dtype=np.int64)


def dataset_seeds(dataset_dir, task: Optional[str] = None) -> np.ndarray:
    """The reset seeds of a rig dataset's episodes, in stored order -> i64[E]
    (``PRNGKey(seed)`` resets episode e's scene as it was demonstrated). ``task``: raise unless
    the dataset's metadata names this task (a seed resets only its own task's scene)."""
    import tensorflow as tf
    import tensorflow_datasets as tfds

    from mla_jax.data.errors import DataError
    from mla_jax.errors import MissingPathError

    path = Path(dataset_dir).expanduser()
    if (path / "meta" / "info.json").is_file():  # hook: a LeRobot export (--format lerobot)
        return _lerobot_seeds(path, task)
    if not (path / "dataset_info.json").is_file():
        raise MissingPathError(f"{path}: no dataset_info.json (not a TFDS dataset directory)")
    builder = tfds.builder_from_directory(str(path))
    if "episode_metadata" not in builder.info.features or "seed" not in builder.info.features["episode_metadata"]:
        raise DataError(f"{path}: its episodes record no episode_metadata/seed (not made by make_demos)",
                        dataset=builder.name)
    recorded = (builder.info.metadata or {}).get("task")
    if task is not None and recorded != task:
        raise DataError(f"{path} holds {recorded!r} episodes, not {task!r}'s", dataset=builder.name)
    ds = builder.as_dataset(split="train", decoders={"steps": tfds.decode.SkipDecoding()})
    ds = ds.map(lambda ep: ep["episode_metadata"]["seed"], num_parallel_calls=tf.data.AUTOTUNE)
    return np.fromiter((int(x) for x in tfds.as_numpy(ds)), np.int64)


def _lerobot_seeds(path: Path, task: Optional[str]) -> np.ndarray:
    """``dataset_seeds`` of a LeRobot export: its episodes table's ``episode_metadata/seed``."""
    import json

    from mla_jax.data.errors import DataError
    from mla_jax.data.lerobot_meta import LeRobotMeta

    ds = LeRobotMeta(path, path.parent.name)
    if not ds.episodes or "seed" not in ds.episodes[0].metadata:
        raise DataError(f"{path}: its episodes record no episode_metadata/seed (not made by make_demos)",
                        dataset=ds.dataset)
    meta = path / "meta" / "mla_rig.json"
    recorded = json.loads(meta.read_text()).get("task") if meta.is_file() else None
    if task is not None and recorded != task:
        raise DataError(f"{path} holds {recorded!r} episodes, not {task!r}'s", dataset=ds.dataset)
    return np.asarray([int(ep.metadata["seed"]) for ep in ds.episodes], np.int64)


def split_episodes(traj, done_phase: int, seeds: np.ndarray, task, *, wrist: bool) -> list:
    """Host-side numpy episodes from a batched ``ExpertTrajectory``; failures come back as ``None``.

    An episode ends at the first step where the expert is in its ``done`` phase (that step,
    whose action holds still, is the last one kept) or at the horizon (``experts.base.episode_cut``).
    """
    from mla_jax.sim.experts.base import episode_cut

    phase = np.asarray(traj.phase)
    success = np.asarray(traj.success)
    obs = observation_arrays(traj.observation, wrist=wrist)
    action = np.asarray(traj.action)
    episodes = []
    for i in range(phase.shape[0]):
        end, ok = episode_cut(phase[i], success[i], done_phase)
        episodes.append(demo_episode(obs, action, i, 0, end, task, seeds[i]) if ok else None)
    return episodes


def observation_arrays(observation, *, wrist: bool) -> dict:
    """The stored observation fields of a batched ``RigObservation`` as numpy ``[B, T, ...]``
    arrays (``wrist_image`` only when ``wrist``)."""
    return {k: np.asarray(getattr(observation, k)) for k in _OBS_KEYS if wrist or k != "wrist_image"}


def demo_episode(obs: dict, action: np.ndarray, i: int, start: int, end: int, task, seed) -> dict:
    """Row ``i``'s frames ``start .. end - 1`` of batched ``observation_arrays`` and actions
    f32[B, T, A*7] as a successful episode for the RLDS writer."""
    return {
        "observation": {k: v[i, start:end] for k, v in obs.items()},
        "action": action[i, start:end],
        "language_instruction": task.instruction,
        "task": task.name,
        "seed": int(seed),
        "success": True,
    }


def collect_episodes(run_batch: Callable[[int], list], num_episodes: int, batch_size: int, max_attempts: int,
                     counts: dict, *, desc: str, progress: bool,
                     none_kept: Callable[[int], str]) -> Iterator[dict]:
    """Yields the first ``num_episodes`` episodes of successive batches, for a lazy writer.

    ``run_batch(start)`` runs the ``batch_size`` episodes ``start ..`` and returns a list of
    episode dicts, with None for each failure (episodes it drops silently count only as
    attempted); batches run while fewer than ``num_episodes`` are kept and fewer than
    ``max_attempts`` attempted. ``counts`` (``attempted``, ``failed``, ``kept``) is updated in
    place, for the caller's summary and metadata. Raises ``RuntimeError(none_kept(attempted))``
    when no episode is kept.
    """
    from tqdm import tqdm

    bar = tqdm(total=num_episodes, desc=desc, unit="ep", disable=not progress)
    try:
        while counts["kept"] < num_episodes and counts["attempted"] < max_attempts:
            batch = run_batch(counts["attempted"])
            counts["attempted"] += batch_size
            for ep in batch:
                if ep is None:
                    counts["failed"] += 1
                elif counts["kept"] < num_episodes:
                    counts["kept"] += 1
                    bar.update(1)
                    yield ep
            bar.set_postfix(failed=counts["failed"], attempted=counts["attempted"])
    finally:
        bar.close()
    if counts["kept"] == 0:
        raise RuntimeError(none_kept(counts["attempted"]))


def generate_demos(task_name: str, num_episodes: int, out_dir, *, batch_size: int = 16, seed: int = 0,
                   max_attempts: Optional[int] = None, overwrite: bool = False, progress: bool = True,
                   num_points: int = 1024, action_noise: tuple[float, float] = (0.0, 0.0),
                   wrist_camera: Optional[bool] = None, data_format: str = "rlds") -> dict:
    """Rolls the expert until ``num_episodes`` successes (or ``max_attempts`` episodes) and writes them.

    ``action_noise``: (metres, radians) of Gaussian noise on the actions the expert executes while
    its clean actions are recorded (``experts.ActionNoise``; recovery demonstrations), kept in the
    dataset's metadata as ``action_noise``. ``wrist_camera``: record the camera on arm 0's hand
    (``wrist_image``) whatever the task says (None: the task's choice; metadata ``wrist_image_present``).
    ``data_format``: 'rlds' (``rlds_writer``) or 'lerobot' (LeRobot v3.0, ``data.lerobot_writer``).

    Returns a summary dict (``path``, ``num_episodes``, ``num_attempted``, ``num_failed``,
    ``success_rate``, ``seconds``). Raises ``RuntimeError`` if no episode succeeds.
    """
    import mla_jax  # noqa: F401  (XLA flags before jax)
    import jax

    from mla_jax.sim import env as env_lib, experts, rlds_writer
    from mla_jax.sim.tasks import get_task

    if num_episodes <= 0 or batch_size <= 0:
        raise ValueError(f"num_episodes and batch_size must be positive, got {num_episodes}, {batch_size}")
    if data_format not in FORMATS:
        raise ValueError(f"data_format must be one of {FORMATS}, got {data_format!r}")
    if data_format == "lerobot":  # hook: same episodes and arguments, the LeRobot v3.0 writer
        from mla_jax.data.lerobot_writer import write_lerobot_dataset as write_dataset
    else:
        write_dataset = rlds_writer.write_rlds_dataset
    max_attempts = max_attempts if max_attempts is not None else 2 * num_episodes + 2 * batch_size
    task = get_task(task_name)
    env = env_lib.make_env(task, num_points=num_points, wrist_camera=wrist_camera)
    expert = experts.make_expert(env)
    noise = experts.ActionNoise(*action_noise)
    run = experts.make_expert_rollout(env, expert, task.episode_length, observe=True, action_noise=noise)
    wrist = len(env.scene.cameras) > 1
    cam = env.scene.main_camera
    counts = {"attempted": 0, "failed": 0, "kept": 0}
    t0 = time.time()

    def run_batch(start: int) -> list:
        seeds = episode_seeds(seed, start, batch_size)
        _, traj = run(jax.vmap(jax.random.PRNGKey)(seeds))
        return split_episodes(traj, expert.done_phase, seeds, task, wrist=wrist)

    path = write_dataset(
        collect_episodes(run_batch, num_episodes, batch_size, max_attempts, counts, desc=f"demos {task_name}",
                         progress=progress,
                         none_kept=lambda n: f"task {task_name!r}: the expert failed all {n} episodes"),
        out_dir,
        rlds_writer.dataset_name(task_name),
        image_hw=(cam.height, cam.width),
        num_arms=task.num_arms,
        num_points=num_points,
        num_objects=env.num_objects,
        overwrite=overwrite,
        description=f"Scripted-expert demonstrations of the MLA rig task {task_name!r}: {task.instruction}.",
        final_metadata=lambda: {
            "episodes_attempted": counts["attempted"],
            "episodes_failed": counts["failed"],
            "expert_success_rate": (counts["attempted"] - counts["failed"]) / max(counts["attempted"], 1),
        },
        task=task_name,
        instruction=task.instruction,
        control_dt=env.control_dt,
        physics_timestep=env.scene.physics.timestep,
        camera=cam.name,
        run_seed=seed,
        action_noise={"pos": noise.pos, "rot": noise.rot},
        seed_stride=SEED_STRIDE,
    )
    summary = {
        "path": str(path),
        "num_episodes": counts["kept"],
        "num_attempted": counts["attempted"],
        "num_failed": counts["failed"],
        "success_rate": (counts["attempted"] - counts["failed"]) / max(counts["attempted"], 1),
        "seconds": time.time() - t0,
    }
    if counts["kept"] < num_episodes:
        print(f"warning: only {counts['kept']} of {num_episodes} episodes succeeded within {max_attempts} attempts",
              file=sys.stderr)
    return summary


@report_user_errors
def main(argv=None) -> int:
    from mla_jax.sim.tasks import TASK_NAMES

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", required=True, choices=TASK_NAMES)
    parser.add_argument("--episodes", type=int, required=True, help="successful demonstrations to write")
    parser.add_argument("--out", type=Path, required=True,
                        help="dataset root (the dataset goes to OUT/mla_rig_<task>/1.0.0, "
                             "or OUT/mla_rig_<task>/lerobot with --format lerobot)")
    parser.add_argument("--batch", type=int, default=16, help="environments per jitted rollout")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-attempts", type=int, default=None, help="stop after this many episodes (default 2N + 2B)")
    parser.add_argument("--num-points", type=int, default=1024)
    parser.add_argument("--action-noise", type=float, nargs=2, default=(0.0, 0.0), metavar=("METRES", "RADIANS"),
                        help="Gaussian noise on the executed actions, position per axis and rotation per angle; "
                             "the clean expert actions are recorded (recovery demonstrations, DART)")
    parser.add_argument("--wrist-camera", action="store_true",
                        help="also record the camera on arm 0's hand (observation/wrist_image), for policies "
                             "that read it (config.model.modalities with 'wrist_image')")
    parser.add_argument("--format", choices=FORMATS, default="rlds",
                        help="rlds: OUT/mla_rig_<task>/1.0.0 (TFDS); lerobot: OUT/mla_rig_<task>/lerobot "
                             "(LeRobot v3.0, mp4 cameras; see mla_jax.data.lerobot)")
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    from mla_jax.compile_cache import enable_compile_cache

    enable_compile_cache()
    summary = generate_demos(
        args.task, args.episodes, args.out, batch_size=args.batch, seed=args.seed, max_attempts=args.max_attempts,
        overwrite=args.overwrite, progress=not args.no_progress, num_points=args.num_points,
        action_noise=tuple(args.action_noise), wrist_camera=True if args.wrist_camera else None,
        data_format=args.format,
    )
    print(
        f"wrote {summary['num_episodes']} episodes to {summary['path']} "
        f"({summary['num_failed']} of {summary['num_attempted']} failed, "
        f"expert success {summary['success_rate']:.1%}, {summary['seconds']:.0f} s)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
