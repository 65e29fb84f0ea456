"""Which diffusion target, DDIM spacing and action normalization let a policy succeed in the rig.

A small, fast stand-in for the policy isolates the choices of the action head from the rest of
the model: an MLP denoiser (its input the privileged state, i.e. robot state + object poses, the
noisy action chunk and a timestep embedding) trained on a rig dataset's recorded action chunks,
then run closed loop through the fused evaluator on reset keys no demonstration used, exactly as
``evaluate.py`` runs a checkpoint (chunks of H actions, the first k executed per call).

    python bench/bench_denoiser_targets.py --data runs/ladder/demos/mla_rig_press_stamp/1.0.0 \\
        --prediction sample --spacing trailing [--norm minmax --width 512 --steps 10000]

A deterministic regressor (``--prediction regression``: the MLP maps the state to the chunk
directly, trained with MSE) is the non-diffusion reference. One line of JSON per run.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import mla_jax  # noqa: F401  (XLA flags before jax)
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from mla_jax.data import reader, standardize as std
from mla_jax.data.registry import get_spec
from mla_jax.evaluation.report import wilson_interval
from mla_jax.evaluation.rollout import Controller, evaluation_keys, make_fused_evaluation
from mla_jax.model import diffusion
from mla_jax.sim.env import make_env
from mla_jax.sim.tasks import get_task


def load_chunks(data_dir: str, horizon: int):
    """Privileged states f32[N, S] and action chunks f32[N, H*A] (clamped at episode ends)."""
    path = pathlib.Path(data_dir)
    name = path.parent.name
    spec = get_spec(name)
    ds = reader.episode_dataset(reader.open_builder(str(path), name), "train", keys=std.step_keys(spec), seed=0,
                                shuffle=False)
    states, chunks = [], []
    for raw in reader.numpy_episodes(ds):
        ep = std.with_privileged_state(std.standardize(raw, name, spec))
        t = np.arange(len(ep.action))
        idx = np.minimum(t[:, None] + np.arange(horizon)[None], len(ep.action) - 1)
        states.append(ep.state)
        chunks.append(ep.action[idx].reshape(len(t), -1))
    return np.concatenate(states).astype(np.float32), np.concatenate(chunks).astype(np.float32), name


class Denoiser(nn.Module):
    width: int
    out_dim: int
    with_noise: bool = True

    @nn.compact
    def __call__(self, state, x_t=None, t=None):
        parts = [state]
        if self.with_noise:
            freqs = 2.0 ** jnp.arange(16)
            phase = t[:, None] / 100.0 * freqs
            parts += [x_t, jnp.sin(phase), jnp.cos(phase)]
        h = jnp.concatenate(parts, -1)
        for _ in range(3):
            h = nn.gelu(nn.Dense(self.width)(h))
        return nn.Dense(self.out_dim)(h)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="a rig RLDS dataset version dir recorded with object poses")
    p.add_argument("--prediction", default="sample", choices=diffusion.PREDICTION_TYPES + ("regression",))
    p.add_argument("--spacing", default="trailing", choices=diffusion.TIMESTEP_SPACINGS)
    p.add_argument("--no-clip", action="store_true", help="do not clip the x0 estimate to [-1, 1]")
    p.add_argument("--norm", default="minmax", choices=("minmax", "quantile"), help="action range mapped to [-1, 1]")
    p.add_argument("--width", type=int, default=512)
    p.add_argument("--steps", type=int, default=10000)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--lr", type=float, default=1e-3, help="peak learning rate (cosine decay to 0)")
    p.add_argument("--horizon", type=int, default=8)
    p.add_argument("--execute", type=int, default=4)
    p.add_argument("--ddim-steps", type=int, default=4)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--eval-batch", type=int, default=25)
    args = p.parse_args(argv)

    states, chunks, name = load_chunks(args.data, args.horizon)
    task = name.removeprefix("mla_rig_")
    s_mean, s_std = states.mean(0), states.std(0) + 1e-3
    lo, hi = ((chunks.min(0), chunks.max(0)) if args.norm == "minmax"
              else (np.quantile(chunks, 0.01, 0), np.quantile(chunks, 0.99, 0)))
    centre, half = (hi + lo) / 2, np.maximum((hi - lo) / 2, 1e-3)
    xs = jnp.asarray((states - s_mean) / s_std)
    ys = jnp.asarray(np.clip((chunks - centre) / half, -1, 1))
    regression = args.prediction == "regression"
    net = Denoiser(args.width, ys.shape[1], with_noise=not regression)
    schedule = diffusion.make_schedule(100)
    params = net.init(jax.random.key(0), xs[:1], ys[:1], jnp.zeros((1,)))
    tx = optax.adamw(optax.cosine_decay_schedule(args.lr, args.steps), weight_decay=1e-4)
    opt_state = tx.init(params)

    def loss_fn(params, key):
        k_i, k_t, k_e = jax.random.split(key, 3)
        i = jax.random.randint(k_i, (args.batch,), 0, xs.shape[0])
        if regression:
            return jnp.mean((net.apply(params, xs[i]) - ys[i]) ** 2)
        t = jax.random.randint(k_t, (args.batch,), 0, schedule.num_train_steps)
        eps = jax.random.normal(k_e, ys[i].shape)
        x_t = diffusion.q_sample(schedule, ys[i], t, eps)
        target = diffusion.training_target(schedule, ys[i], eps, t, args.prediction)
        return jnp.mean((net.apply(params, xs[i], x_t, t.astype(jnp.float32)) - target) ** 2)

    @jax.jit
    def train_step(params, opt_state, key):
        loss, grads = jax.value_and_grad(loss_fn)(params, key)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    start = time.perf_counter()
    key = jax.random.key(1)
    for _ in range(args.steps):
        key, sub = jax.random.split(key)
        params, opt_state, loss = train_step(params, opt_state, sub)
    train_s = time.perf_counter() - start

    env = make_env(get_task(task))
    h, k = args.horizon, args.execute

    def act(carry, sim_states, rig, key):
        obs = (jnp.concatenate([rig.state, rig.object_pose], -1) - s_mean) / s_std
        if regression:
            y = net.apply(params, obs)
        else:
            x_T = diffusion.gaussian(key, (obs.shape[0], ys.shape[1]))  # one key per environment
            denoise = lambda x, t: net.apply(params, obs, x, t.astype(jnp.float32))
            y = diffusion.sample(denoise, schedule, x_T, args.ddim_steps, spacing=args.spacing,
                                 prediction_type=args.prediction, clip_sample=not args.no_clip)
        y = jnp.clip(y, -1, 1) * half + centre
        return y.reshape(obs.shape[0], h, -1)[:, :k], carry

    run = make_fused_evaluation(env, Controller(init=lambda b: None, act=act, observes=True, actions_per_call=k,
                                                renders=False))
    successes = []
    for i in range(-(-args.episodes // args.eval_batch)):
        out = run(*evaluation_keys(0, task, i, args.eval_batch))  # evaluate.py's episodes
        successes += np.asarray(out.success).tolist()
    successes = successes[: args.episodes]
    low, high = wilson_interval(int(sum(successes)), len(successes))
    print(json.dumps({"task": task, "prediction": args.prediction, "spacing": args.spacing, "clip": not args.no_clip,
                      "norm": args.norm, "width": args.width, "steps": args.steps,
                      "batch": args.batch, "lr": args.lr, "final_loss": float(loss),
                      "train_s": round(train_s, 1), "successes": int(sum(successes)), "episodes": len(successes),
                      "wilson95": [round(low, 3), round(high, 3)]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
