"""The rig as a remote client of a policy server: success rates of a served policy.

    python -m mla_jax.serving.rig_client --server ws://HOST:8000 --task press_stamp --episodes 20 [--batch 10]

B environments (MJX) run at once; at every policy call their observations go to the server as
one batched request, and the first k actions of each returned chunk are executed (k: the
server's ``action.execute_steps`` unless ``--execute-steps``). Reset keys are ``evaluate.py``'s
for the same ``--seed``, so a served policy is scored on the episodes the fused evaluator uses,
and the report (``--out``/report.json) has the evaluator's format.
"""
from __future__ import annotations

import argparse
import pathlib
import sys
import time

import mla_jax  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np

from mla_jax.errors import ConfigError, report_user_errors

_SENT = {"image": "observation/image", "point_cloud": "observation/point_cloud", "tactile": "observation/tactile",
         "state": "observation/state", "object_pose": "observation/object_pose",
         "fingertip_pos": "observation/fingertip_pos", "num_valid_points": "observation/num_valid_points"}


def requests_from(rig, instruction: str, wanted: set) -> list[dict]:
    """Batched rig observations (numpy, leading axis B) -> one request dict per environment,
    holding the keys the server's metadata asks for."""
    fields = {name: np.asarray(getattr(rig, name)) for name, key in _SENT.items() if key in wanted}
    b = next(iter(fields.values())).shape[0]
    out = []
    for i in range(b):
        request = {_SENT[name]: value[i] for name, value in fields.items()}
        if "observation/num_valid_points" in request:
            request["observation/num_valid_points"] = int(request["observation/num_valid_points"])
        request["prompt"] = instruction
        out.append(request)
    return out


def evaluate_remote(client, task_name: str, episodes: int, batch: int, *, seed: int = 0,
                    execute_steps=None, max_steps=None):
    """-> (TaskResult, seconds). ``client``: a connected :class:`mla_jax.serving.client.PolicyClient`."""
    from mla_jax.evaluation import report as report_lib
    from mla_jax.evaluation import rollout
    from mla_jax.sim.env import make_env
    from mla_jax.sim.tasks import get_task

    meta = client.metadata
    env = make_env(get_task(task_name))
    if int(meta.get("num_arms", env.num_arms)) != env.num_arms:
        raise ConfigError(f"the served policy has {meta['num_arms']} arm(s), task {task_name!r} has {env.num_arms}")
    k = int(execute_steps or meta["action"]["execute_steps"])
    horizon = int(max_steps or env.episode_length)
    wanted = set(meta["observation"]) | set(meta.get("optional", ()))
    renders = bool(wanted & {"observation/image", "observation/point_cloud"})
    batch = min(batch, episodes)

    reset = jax.jit(jax.vmap(env.reset))
    observe = jax.jit(jax.vmap(lambda s: env.observe(s, render=renders)))
    control_step = rollout.make_control_step(env, horizon)

    @jax.jit
    def execute(states, chunk, t0):  # chunk: f32[B, k, D] -> states, success bool[k, B], progress f32[B]
        states, (success, progress) = jax.lax.scan(control_step, states, (jnp.swapaxes(chunk, 0, 1),
                                                                           t0 + jnp.arange(k)))
        return states, success, progress[-1]

    success, progress, length = [], [], []
    start = time.perf_counter()
    for i in range(-(-episodes // batch)):
        keys, _ = rollout.evaluation_keys(seed, task_name, i, batch)
        states = reset(keys)
        first = np.full(batch, horizon, np.int64)
        for t0 in range(0, horizon, k):
            rig = jax.device_get(observe(states))
            actions = np.asarray(client.infer_batch(requests_from(rig, env.instruction, wanted))["actions"])
            if actions.shape[:2] != (batch, meta["action"]["shape"][0]) or actions.shape[2] != env.action_dim:
                raise ConfigError(f"the server answered actions of shape {actions.shape}, expected "
                                  f"({batch}, {meta['action']['shape'][0]}, {env.action_dim})")
            states, step_success, prog = execute(states, jnp.asarray(actions[:, :k], jnp.float32), t0)
            step_success = np.asarray(step_success)  # [k, B]
            for j in range(k):
                newly = (first == horizon) & step_success[j] & (t0 + j < horizon)
                first[newly] = t0 + j + 1
        take = min(batch, episodes - i * batch)
        success += np.asarray(jax.vmap(env.success)(states))[:take].tolist()
        progress += np.asarray(prog)[:take].tolist()
        length += first[:take].tolist()
    return report_lib.summarize_task(task_name, success, progress, length), time.perf_counter() - start


@report_user_errors
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--server", default="ws://localhost:8000")
    p.add_argument("--task", required=True)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--batch", type=int, default=8, help="environments run at once (one batched request per call)")
    p.add_argument("--seed", type=int, default=0, help="reset keys as evaluate.py --seed")
    p.add_argument("--execute-steps", type=int, default=None, help="default: the server's")
    p.add_argument("--max-steps", type=int, default=None, help="control steps per episode (default: the task's)")
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("eval_remote"))
    args = p.parse_args(argv)
    if args.episodes < 1 or args.batch < 1:
        p.error("--episodes and --batch must be >= 1")
    from mla_jax.compile_cache import enable_compile_cache
    from mla_jax.evaluation import report as report_lib
    from mla_jax.serving.client import PolicyClient

    enable_compile_cache()
    with PolicyClient(args.server) as client:
        result, seconds = evaluate_remote(client, args.task, args.episodes, args.batch, seed=args.seed,
                                          execute_steps=args.execute_steps, max_steps=args.max_steps)
    path = report_lib.write_report(args.out / "report.json", [result],
                                   {"server": args.server, "episodes": args.episodes, "batch": args.batch,
                                    "seed": args.seed, "seconds": seconds})
    print(report_lib.format_table([result]))
    print(f"report: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
