"""Closed-loop evaluation in the rig: success rates with Wilson 95% intervals, videos, a report.

    python evaluate.py --checkpoint WORKDIR --tasks press_stamp,lift_fragile --episodes 20 --batch 8
    python evaluate.py --expert --tasks press_stamp --episodes 8          # the scripted experts
    python evaluate.py --expert --blind tactile --tasks wipe_board_hidden  # their touch-blind variants
    python evaluate.py --expert --blind tactile --blind-rule offset --tasks press_stamp_hidden  # pressing by command
    python evaluate.py --checkpoint WORKDIR --tasks press_stamp --baseline  # + the Python-loop baseline
    python evaluate.py --checkpoint POST_WORKDIR --predictions 4 [--data DIR]  # next-keyframe figures
    python evaluate.py --checkpoint WORKDIR --tasks lift_fragile --execution keyframes [--keyframe-timeout 15]
    python evaluate.py --checkpoint WORKDIR --tasks press_stamp --probe colour  # unseen colours, sizes, a distractor

Each batch of B environments is one compiled program (render -> point cloud -> tokenize ->
KV-cached DDIM -> unnormalize -> IK -> physics, scanned over the episode). The report
(``--out``/report.json) has per task the success rate, its interval, mean progress and
episode length, and every episode's outcome.

Execution (``--execution``): 'chunks' executes the first ``--execute-steps`` actions of each
predicted chunk as per-step end-effector deltas, one policy call every k control steps (for
policies trained on recorded per-step actions). 'keyframes' treats the policy's first action as
the next keyframe (pose delta from the current state to the keyframe's state, and its gripper
value, as ``config.data.action_source=keyframe`` trains it) and servos the arm to that absolute
pose from the measured pose, within the rig's per-step limits, until it is reached within
``--keyframe-pos-tol`` / ``--keyframe-rot-tol`` and the gripper has acted, or
``--keyframe-timeout`` steps have passed; then the policy is called again, per environment
(``mla_jax.evaluation.rollout.keyframe_controller``; RLBench's planner does this for PerAct and
MLA). The default follows the checkpoint: 'keyframes' when it was trained on keyframe actions
(its ``data.action_source``, or the registry default of its datasets when that is '': the rig's
is 'keyframe'), else 'chunks'.

Generalization probes (``--probe colour|size|distractor``, ``mla_jax.sim.probes``): the same
reset keys with unseen object colours, unseen sizes of the grasped part, or an extra object on
the table; the report goes to ``CHECKPOINT/eval_probe_<probe>`` unless ``--out`` says otherwise.
"""
from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
import time

import mla_jax  # noqa: F401  (XLA flags before jax)
import jax
import numpy as np
from tqdm import tqdm

from mla_jax import viz
from mla_jax.compile_cache import enable_compile_cache
from mla_jax.errors import report_user_errors
from mla_jax.evaluation import report as report_lib
from mla_jax.evaluation import rollout, video
from mla_jax.model import diffusion
from mla_jax.sim.experts.base import BLIND_RULES
from mla_jax.sim.probes import PROBES


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", type=pathlib.Path, help="training workdir or one checkpoint step folder")
    src.add_argument("--expert", action="store_true", help="evaluate the tasks' scripted experts instead")
    p.add_argument("--blind", choices=("tactile",), default=None,
                   help="with --expert: the touch-blind expert (its force decisions replaced by the nominal "
                        "episode's; tasks with hidden physics, mla_jax.sim.experts.BLIND_EXPERTS)")
    p.add_argument("--blind-rule", choices=BLIND_RULES, default="depth",
                   help="with --blind: what replaces the force rule: 'depth' holds the press depth right for the "
                        "nominal episode; 'offset' commands a fixed press step for a fixed time (with actions on "
                        "the measured pose a held step sets the force through the arm's give)")
    p.add_argument("--probe", choices=PROBES, default=None,
                   help="a generalization probe applied to every episode (mla_jax.sim.probes)")
    p.add_argument("--tasks", default="", help="comma-separated task names (required unless --predictions)")
    p.add_argument("--episodes", type=int, default=10, help="episodes per task")
    p.add_argument("--batch", type=int, default=8, help="environments simulated at once")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--demo-resets", type=pathlib.Path, default=None, metavar="DATASET_DIR",
                   help="reset the scenes of this rig dataset's episodes (its first --episodes), e.g. the "
                        "training demonstrations: success there and on fresh resets tells memorizing from "
                        "closed-loop failure (default: fresh reset keys from --seed)")
    p.add_argument("--ddim-steps", type=int, default=None, help="default: the checkpoint's num_ddim_steps")
    p.add_argument("--no-ema", action="store_true",
                   help="run the trained weights even when the checkpoint holds their moving average")
    p.add_argument("--timestep-spacing", choices=diffusion.TIMESTEP_SPACINGS, default=None,
                   help="DDIM timesteps (default: the checkpoint's timestep_spacing)")
    p.add_argument("--execute-steps", type=int, default=None,
                   help="actions of each predicted chunk executed per policy call (default: the checkpoint's)")
    p.add_argument("--ensemble", type=float, default=0.0, metavar="WEIGHT",
                   help="chunks: temporal ensembling, the previous chunk's weight in [0, 1) on the steps it "
                        "also predicted (0: off; 0.5 averages the two predictions)")
    p.add_argument("--noise-scale", type=float, default=None, metavar="S",
                   help="scale of the initial diffusion noise in [0, 1] (1: the trained sampler; 0: deterministic "
                        "DDIM from zeros); default: the checkpoint's eval.noise_scale")
    p.add_argument("--execution", choices=rollout.EXECUTION_MODES, default=None,
                   help="'chunks' (per-step actions, k per call) or 'keyframes' (servo to each predicted keyframe); "
                        "default: 'keyframes' for checkpoints trained on keyframe actions, else 'chunks'")
    p.add_argument("--keyframe-timeout", type=int, default=15,
                   help="keyframes: control steps before giving up a target")
    p.add_argument("--keyframe-pos-tol", type=float, default=0.005, help="keyframes: metres counted as reached")
    p.add_argument("--keyframe-rot-tol", type=float, default=0.05, help="keyframes: radians (each Euler angle)")
    p.add_argument("--keyframe-strategy", choices=("cond", "select"), default="cond",
                   help="keyframes: run the policy only at steps where an environment needs a target (cond) "
                        "or every step, selecting per environment (select)")
    p.add_argument("--max-steps", type=int, default=None, help="control steps per episode (default: the task's)")
    p.add_argument("--videos", type=int, default=2,
                   help="episodes per task saved as GIF with tactile and action traces")
    p.add_argument("--video-size", type=int, default=video.VIEW_SIZE,
                   help="the videos' frame height in pixels (rendered afterwards; the policy's camera keeps its size)")
    p.add_argument("--baseline", action="store_true", help="also time the Python-loop baseline on one batch")
    p.add_argument("--out", type=pathlib.Path, default=None, help="report folder (default: CHECKPOINT/eval)")
    p.add_argument("--predictions", type=int, default=0, metavar="N",
                   help="post-trained checkpoints: N samples per dataset of predicted vs true next keyframe, "
                        "as OUT/predictions/<task>_<i>.png and predictions.json")
    p.add_argument("--data", default=None, help="comma-separated RLDS dataset dirs for --predictions "
                                               "(default: the datasets the checkpoint trained on)")
    args = p.parse_args(argv)
    if not args.tasks and not args.predictions:
        p.error("--tasks is required (unless --predictions N)")
    if args.predictions and not args.checkpoint:
        p.error("--predictions needs --checkpoint")
    if args.episodes < 1 or args.batch < 1:
        p.error("--episodes and --batch must be >= 1")
    if not 0.0 <= args.ensemble < 1.0:
        p.error(f"--ensemble must be in [0, 1), got {args.ensemble}")
    if args.noise_scale is not None and not 0.0 <= args.noise_scale <= 1.0:
        p.error(f"--noise-scale must be in [0, 1], got {args.noise_scale}")
    if args.blind and not args.expert:
        p.error("--blind needs --expert (it selects a scripted expert's variant)")
    if args.blind_rule != "depth" and not args.blind:
        p.error("--blind-rule needs --blind tactile")
    if args.expert and args.execution == "keyframes":
        p.error("--execution keyframes needs a checkpoint (the scripted experts act per step)")
    return args


def load_bundle(checkpoint: pathlib.Path, task_name: str, ema: bool = True) -> rollout.PolicyBundle:
    """The checkpoint as a policy for ``task_name`` (its dataset's statistics), saying when it runs the EMA."""
    from mla_jax.evaluation.bundle import load_policy_bundle

    bundle = load_policy_bundle(checkpoint, task=task_name, ema=ema)
    if bundle.ema:
        print(f"{checkpoint}: running the moving average of the weights (--no-ema for the raw ones)", file=sys.stderr)
    return bundle


def controller_for(args, task, env, batch: int,
                   bundle: rollout.PolicyBundle | None) -> tuple[rollout.Controller, str]:
    """The task's controller and its execution mode ('chunks' or 'keyframes'); ``bundle``: the
    policy (None with ``--expert``)."""
    if args.expert:
        return rollout.expert_controller(env, blind=args.blind_rule if args.blind == "tactile" else False), "chunks"
    from mla_jax.errors import ConfigError
    from mla_jax.training.checkpoints import CheckpointMismatchError

    if "wrist_image" in bundle.config.modalities and len(env.scene.cameras) < 2:
        raise ConfigError(f"the policy reads the wrist camera, and the environment of {task.name!r} renders none: "
                          "build it with make_env(task, wrist_camera=True)")
    if bundle.config.num_arms != env.num_arms:
        raise CheckpointMismatchError(
            f"checkpoint model has num_arms={bundle.config.num_arms}, task {task.name!r} has {env.num_arms}"
        )
    if args.timestep_spacing:
        bundle = dataclasses.replace(bundle, config=dataclasses.replace(bundle.config,
                                                                        timestep_spacing=args.timestep_spacing))
    steps = args.ddim_steps or bundle.config.num_ddim_steps
    execution = rollout.resolve_execution(args.execution, bundle.action_source)
    if execution == "chunks":
        return rollout.mla_policy_controller(bundle, env.instruction, batch, num_steps=steps,
                                             execute_steps=args.execute_steps, ensemble=args.ensemble,
                                             noise_scale=args.noise_scale), execution
    if args.execute_steps not in (None, 1):
        print(f"note: --execute-steps {args.execute_steps} is ignored with keyframe execution "
              "(each call's first action is the next keyframe)", file=sys.stderr)
    policy = rollout.mla_policy_controller(bundle, env.instruction, batch, num_steps=steps, execute_steps=1,
                                           noise_scale=args.noise_scale)
    return rollout.keyframe_controller(policy, env, pos_tol=args.keyframe_pos_tol, rot_tol=args.keyframe_rot_tol,
                                       timeout=args.keyframe_timeout, strategy=args.keyframe_strategy), execution


def evaluate_task(args, name: str, out_dir: pathlib.Path) -> tuple[report_lib.TaskResult, dict]:
    from mla_jax.sim import batching
    from mla_jax.sim.env import make_env
    from mla_jax.sim.tasks import get_task

    task = get_task(name)
    if args.probe:
        from mla_jax.sim.probes import probe_task

        task = probe_task(task, args.probe)  # keeps the name: the same reset keys and statistics
    bundle = None if args.expert else load_bundle(args.checkpoint, name, ema=not args.no_ema)
    # a wrist-camera policy needs the camera on the hand rendered (the tasks leave it off)
    wrist = bundle is not None and "wrist_image" in bundle.config.modalities
    env = make_env(task, wrist_camera=True if wrist else None)
    batch = min(args.batch, args.episodes)
    controller, execution = controller_for(args, task, env, batch, bundle)
    horizon = args.max_steps or env.episode_length
    run = rollout.make_fused_evaluation(env, controller, horizon, record=args.videos > 0)
    num_batches = -(-args.episodes // batch)
    demo_seeds = None
    if args.demo_resets is not None:
        from mla_jax.errors import ConfigError
        from mla_jax.sim.make_demos import dataset_seeds

        demo_seeds = dataset_seeds(args.demo_resets, task=name)
        if demo_seeds.size < args.episodes:
            raise ConfigError(f"--demo-resets {args.demo_resets} holds {demo_seeds.size} episodes, "
                             f"fewer than --episodes {args.episodes}")
        # pad the last batch with the first seed (its rows are not counted)
        demo_seeds = np.concatenate([demo_seeds[:args.episodes],
                                     np.full(num_batches * batch - args.episodes, demo_seeds[0])])
    success, progress, length, timings, videos = [], [], [], [], []
    for i in tqdm(range(num_batches), desc=name, unit="batch"):
        keys, policy_key = rollout.evaluation_keys(args.seed, name, i, batch)
        if demo_seeds is not None:
            keys = jax.vmap(jax.random.PRNGKey)(demo_seeds[i * batch:(i + 1) * batch])  # as make_demos reset them
        start = time.perf_counter()
        outcome = jax.block_until_ready(run(keys, policy_key))
        timings.append(time.perf_counter() - start)
        take = min(batch, args.episodes - i * batch)
        success += np.asarray(outcome.success)[:take].tolist()
        progress += np.asarray(outcome.progress)[:take].tolist()
        length += np.asarray(outcome.length)[:take].tolist()
        if i == 0 and args.videos > 0:
            for e in range(min(args.videos, take)):
                qpos, tactile, actions = (np.asarray(x[e]) for x in (outcome.qpos, outcome.tactile, outcome.actions))
                info = {k: np.asarray(v[e]) for k, v in outcome.info.items()}
                frames = video.episode_video_frames(video.render_view(env, qpos, args.video_size, info), tactile,
                                                    actions)
                videos.append(video.write_video(out_dir / "videos" / f"{name}_{e:02d}.gif", frames))
                # the same episode for the viewer (python -m mla_jax.viz OUT --episode e)
                viz.save_evaluation_episode(out_dir / viz.EPISODES_DIR / f"{name}_{e:02d}.npz", name, qpos,
                                            tactile, actions, bool(np.asarray(outcome.success)[e]),
                                            info=info, probe=args.probe)
    result = report_lib.summarize_task(name, success, progress, length)
    # the first batch includes compilation; the steady rate is over the others when there are any
    steady = timings[1:] or timings
    speed = {
        "compile_and_first_batch_s": timings[0],
        "episodes_per_s": batch / float(np.median(steady)),
        "rate_includes_compile": len(timings) == 1,
        "batch": batch,
        "control_steps": horizon,
        "execution": execution,
        "env_devices": batching.devices_used(batch, batching.env_devices()),  # environments split over
    }
    if args.baseline:
        loop = rollout.make_python_loop(env, controller, horizon)
        keys, policy_key = rollout.evaluation_keys(args.seed, name, 0, batch)
        loop(keys[:1], jax.random.PRNGKey(0))  # compiles every piece once
        start = time.perf_counter()
        loop(keys, policy_key)
        loop_rate = batch / (time.perf_counter() - start)
        speed.update(python_loop_episodes_per_s=loop_rate, fused_over_loop=speed["episodes_per_s"] / loop_rate)
    return result, speed, videos


@report_user_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    enable_compile_cache()
    names = [t.strip() for t in args.tasks.split(",") if t.strip()]
    suffix = f"_probe_{args.probe}" if args.probe else ""
    out_dir = args.out or ((args.checkpoint / f"eval{suffix}") if args.checkpoint else pathlib.Path(
        (f"eval_expert_blind{'_offset' if args.blind_rule == 'offset' else ''}" if args.blind else "eval_expert")
        + suffix))
    if args.predictions:
        from mla_jax.evaluation import predictions

        data = [d for d in (args.data or "").split(",") if d] or None
        written = predictions.write_predictions(args.checkpoint, out_dir / "predictions", data_dirs=data,
                                                num_samples=args.predictions, seed=args.seed)
        print(f"predictions: {len(written['samples'])} figures in {out_dir / 'predictions'}")
        if not names:
            return 0
    results, speeds, videos = [], {}, {}
    for name in names:
        result, speed, videos[name] = evaluate_task(args, name, out_dir)
        results.append(result)
        speeds[name] = speed
    meta = {
        "checkpoint": str(args.checkpoint) if args.checkpoint else (
            f"scripted expert, touch-blind ({args.blind_rule} rule)" if args.blind else "scripted expert"),
        "episodes": args.episodes,
        "batch": args.batch,
        "seed": args.seed,
        "probe": args.probe,
        "reset_keys": f"episodes of {args.demo_resets}" if args.demo_resets else "fresh (evaluation_keys)",
        # the execution overrides (None: the checkpoint's own settings)
        "overrides": {"ddim_steps": args.ddim_steps, "execute_steps": args.execute_steps,
                      "execution": args.execution, "ensemble": args.ensemble,
                      "noise_scale": args.noise_scale, "no_ema": args.no_ema,
                      "timestep_spacing": args.timestep_spacing},
        "speed": speeds,
    }
    path = report_lib.write_report(out_dir / "report.json", results, meta)
    report_lib.write_html_report(out_dir / "report.html", results, meta, videos)
    print(report_lib.format_table(results))
    for name, s in speeds.items():
        line = (f"{name}: {s['episodes_per_s']:.2f} episodes/s fused (B={s['batch']} over {s['env_devices']} device(s), "
                f"{s['execution']} execution)")
        if s["rate_includes_compile"]:
            line += " (one batch only: includes compilation)"
        if "fused_over_loop" in s:
            line += f", {s['python_loop_episodes_per_s']:.3f} Python loop, ratio {s['fused_over_loop']:.1f}x"
        print(line)
    print(f"report: {path} (and {path.with_suffix('.html').name} beside it)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
