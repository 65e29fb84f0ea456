"""Episode viewer: one episode of a rig dataset or of an evaluation as a rerun recording (.rrd).

    python -m mla_jax.viz DATASET_DIR --episode N [--out FILE.rrd]   # an RLDS dataset's episode N
    python -m mla_jax.viz EVAL_DIR --episode N [--task T]            # an evaluation's recorded episode

Everything lies on one ``step`` timeline (the control step):

* ``camera/image``, ``camera/depth``, ``world/points`` (the point cloud, world frame),
  ``wrist/image`` when recorded;
* ``tactile/arm{a}/{left,right}_{normal,shear}``: the pads' forces (N);
* ``state/arm{a}/{x,y,z,roll,pitch,yaw,gripper}`` (datasets) and ``action/arm{a}/...``: the
  recorded action; for an evaluation ``action/commanded/arm{a}/...`` (what the policy sent) and
  ``action/executed/arm{a}/...`` (after the rig's per-step limits, ``sim.control.clip_action``).

Evaluations keep the episodes they make videos of (``evaluate.py --videos N``) as
``EVAL_DIR/episodes/<task>_<e>.npz`` (positions, tactile features, commanded actions, the task's
events and the probe); the viewer renders the camera, depth and point cloud from those positions
with each frame's episode model (as the policy's camera saw it).
Open a recording with the rerun viewer (``rerun FILE.rrd``; ``pip install rerun-sdk``).
"""
from __future__ import annotations

import argparse
import json
import pathlib
from typing import Optional, Sequence

import numpy as np

from mla_jax.data.errors import DataError
from mla_jax.types import ACTION_DIM_PER_ARM, TACTILE_DIM_PER_ARM

TIMELINE = "step"
POSE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")
# (name, index in the 12-value per-arm tactile layout)
TACTILE_TRACES = (("left_normal", 0), ("left_shear", 1), ("right_normal", 6), ("right_shear", 7))
EPISODES_DIR = "episodes"  # inside an evaluation's output directory


def _rerun():
    try:
        import rerun as rr
    except ImportError as e:  # an optional dependency: only the viewer needs it
        raise ImportError("the episode viewer needs rerun-sdk: pip install 'mla-jax[viz]' (or rerun-sdk)") from e
    return rr


INFO_PREFIX = "info."  # an evaluation episode's per-step task events: npz keys info.<name>


def save_evaluation_episode(path: str | pathlib.Path, task: str, qpos: np.ndarray, tactile: np.ndarray,
                            actions: np.ndarray, success: bool, *, info: Optional[dict] = None,
                            probe: Optional[str] = None) -> pathlib.Path:
    """Keeps one evaluated episode for the viewer: ``qpos f32[T, nq]`` before each step,
    ``tactile f32[T, A, 12]`` before each step, ``actions f32[T, A*7]`` as the policy commanded them;
    ``info`` ({name: [T, ...]}, ``EpisodeOutcome.info``): the task's events per step, from which the
    viewer rebuilds each frame's episode model (a hidden spring, wiped cells, a probe's colours);
    ``probe``: the generalization probe the episode ran under (``mla_jax.sim.probes``), if any."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    events = {INFO_PREFIX + k: np.asarray(v) for k, v in (info or {}).items()}
    np.savez_compressed(path, task=np.array(task), probe=np.array(probe or ""), qpos=np.asarray(qpos, np.float32),
                        tactile=np.asarray(tactile, np.float32), actions=np.asarray(actions, np.float32),
                        success=np.array(bool(success)), **events)
    return path


def read_dataset_episode(directory: str | pathlib.Path, index: int) -> dict:
    """Episode ``index`` (file order) of a rig RLDS dataset directory as numpy arrays with a
    leading step axis: ``observation`` (a dict of the stored fields), ``action``, ``instruction``."""
    import tensorflow_datasets as tfds

    directory = pathlib.Path(directory)
    if not (directory / "dataset_info.json").is_file():
        raise DataError("no dataset_info.json (not a TFDS/RLDS dataset directory)", dataset=str(directory))
    builder = tfds.builder_from_directory(str(directory))
    total = builder.info.splits["train"].num_examples
    if not 0 <= index < total:
        raise DataError(f"episode {index} does not exist (the dataset holds {total})", dataset=str(directory))
    episode = next(iter(tfds.as_numpy(builder.as_dataset(split="train", shuffle_files=False).skip(index).take(1))))
    steps = list(episode["steps"])
    if not steps:
        raise DataError(f"episode {index} has no steps", dataset=str(directory))
    observation = {key: np.stack([s["observation"][key] for s in steps]) for key in steps[0]["observation"]}
    instruction = steps[0].get("language_instruction", b"")
    return {
        "observation": observation,
        "action": np.stack([s["action"] for s in steps]).astype(np.float32),
        "instruction": instruction.decode() if isinstance(instruction, bytes) else str(instruction),
    }


def _log_pose_scalars(rr, rec, prefix: str, values: np.ndarray) -> None:
    """values f32[A*7]: per arm the 7 named numbers under ``prefix``/arm{a}/..."""
    for arm in range(values.shape[0] // ACTION_DIM_PER_ARM):
        for j, name in enumerate(POSE_NAMES):
            rec.log(f"{prefix}/arm{arm}/{name}", rr.Scalars([float(values[arm * ACTION_DIM_PER_ARM + j])]))


def _log_tactile(rr, rec, tactile: np.ndarray) -> None:
    """tactile f32[A, 12]"""
    for arm in range(tactile.shape[0]):
        for name, index in TACTILE_TRACES:
            rec.log(f"tactile/arm{arm}/{name}", rr.Scalars([float(tactile[arm, index])]))


def record_dataset_episode(directory: str | pathlib.Path, index: int, out: str | pathlib.Path) -> pathlib.Path:
    """Writes episode ``index`` of a rig dataset to ``out`` (.rrd)."""
    rr = _rerun()
    episode = read_dataset_episode(directory, index)
    obs, actions = episode["observation"], episode["action"]
    rec = rr.RecordingStream("mla_jax_episode")
    rec.save(str(out))
    rec.log("instruction", rr.TextDocument(episode["instruction"]), static=True)
    for t in range(actions.shape[0]):
        rec.set_time(TIMELINE, sequence=t)
        rec.log("camera/image", rr.Image(obs["image"][t]))
        if "depth" in obs:
            rec.log("camera/depth", rr.DepthImage(obs["depth"][t], meter=1.0))
        if "wrist_image" in obs and obs["wrist_image"][t].any():
            rec.log("wrist/image", rr.Image(obs["wrist_image"][t]))
        if "point_cloud" in obs:
            rec.log("world/points", rr.Points3D(obs["point_cloud"][t]))
        if "tactile" in obs:
            _log_tactile(rr, rec, obs["tactile"][t].reshape(-1, TACTILE_DIM_PER_ARM))
        if "state" in obs:
            _log_pose_scalars(rr, rec, "state", obs["state"][t])
        _log_pose_scalars(rr, rec, "action", actions[t])
    rec.flush()
    return pathlib.Path(out)


def record_evaluation_episode(eval_dir: str | pathlib.Path, index: int, out: str | pathlib.Path,
                              task: Optional[str] = None, size: Optional[int] = None) -> pathlib.Path:
    """Writes an evaluation's recorded episode ``index`` (of ``task``, default: the only task
    with recorded episodes) to ``out`` (.rrd), the cameras rendered from the recorded positions."""
    import jax

    from mla_jax.evaluation.video import VIEW_SIZE, render_observations
    from mla_jax.sim import control
    from mla_jax.sim.env import make_env
    from mla_jax.sim.tasks import get_task

    rr = _rerun()
    path = _evaluation_episode_path(pathlib.Path(eval_dir), index, task)
    try:
        saved = dict(np.load(path))
    except (OSError, ValueError) as e:
        raise DataError(f"cannot be read as a recorded episode ({e})", dataset=str(path)) from e
    missing = sorted({"task", "qpos", "tactile", "actions"} - set(saved))
    if missing:
        raise DataError(f"missing {missing} (not written by evaluate.py)", dataset=str(path))
    rig_task = get_task(str(saved["task"]))
    probe = str(saved.get("probe", ""))
    if probe:
        from mla_jax.sim.probes import probe_task

        rig_task = probe_task(rig_task, probe)
    env = make_env(rig_task)
    info = {k[len(INFO_PREFIX):]: v for k, v in saved.items() if k.startswith(INFO_PREFIX)} or None
    images, depths, points = render_observations(env, saved["qpos"], size or VIEW_SIZE, info)
    executed = np.asarray(jax.vmap(lambda a: control.clip_actions(a, env.num_arms))(saved["actions"]))
    rec = rr.RecordingStream("mla_jax_evaluation")
    rec.save(str(out))
    rec.log("instruction", rr.TextDocument(env.instruction), static=True)
    rec.log("outcome", rr.TextDocument("success" if bool(saved.get("success", False)) else "failure"), static=True)
    for t in range(saved["qpos"].shape[0]):
        rec.set_time(TIMELINE, sequence=t)
        rec.log("camera/image", rr.Image(images[t]))
        rec.log("camera/depth", rr.DepthImage(depths[t], meter=1.0))
        rec.log("world/points", rr.Points3D(points[t]))
        _log_tactile(rr, rec, saved["tactile"][t])
        _log_pose_scalars(rr, rec, "action/commanded", saved["actions"][t])
        _log_pose_scalars(rr, rec, "action/executed", executed[t])
    rec.flush()
    return pathlib.Path(out)


def _evaluation_episode_path(eval_dir: pathlib.Path, index: int, task: Optional[str]) -> pathlib.Path:
    folder = eval_dir / EPISODES_DIR
    found = sorted(folder.glob("*.npz")) if folder.is_dir() else []
    if not found:
        raise DataError(f"no recorded episodes under {EPISODES_DIR}/ (evaluate.py --videos N keeps N per task)", dataset=str(eval_dir))
    tasks = sorted({p.stem.rsplit("_", 1)[0] for p in found})
    if task is None:
        if len(tasks) > 1:
            raise DataError(f"episodes of several tasks {tasks}; choose one with --task", dataset=str(eval_dir))
        task = tasks[0]
    path = folder / f"{task}_{index:02d}.npz"
    if not path.is_file():
        kept = sorted(p.stem for p in found)
        raise DataError(f"no recorded episode {index} of task {task!r} (kept: {kept})", dataset=str(eval_dir))
    return path


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mla_jax.viz", description=__doc__.split("\n\n")[0])
    p.add_argument("path", help="a rig RLDS dataset directory (with dataset_info.json) or an evaluation's --out directory")
    p.add_argument("--episode", type=int, default=0, help="the episode's index")
    p.add_argument("--task", default=None, help="evaluations of several tasks: which task's episode")
    p.add_argument("--size", type=int, default=None, help="evaluations: the rendered camera's height in pixels")
    p.add_argument("--out", default=None, help="the .rrd file to write (default: beside the input)")
    args = p.parse_args(argv)
    path = pathlib.Path(args.path)
    if (path / "dataset_info.json").is_file():
        out = pathlib.Path(args.out or path / f"episode_{args.episode:04d}.rrd")
        record_dataset_episode(path, args.episode, out)
    elif (path / "report.json").is_file() or (path / EPISODES_DIR).is_dir():
        out = pathlib.Path(args.out or path / f"{args.task or 'episode'}_{args.episode:02d}.rrd")
        record_evaluation_episode(path, args.episode, out, task=args.task, size=args.size)
    else:
        p.error(f"{path} is neither a dataset directory (dataset_info.json) nor an evaluation directory (report.json)")
    print(json.dumps({"recording": str(out)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
