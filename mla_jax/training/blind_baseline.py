"""The blind-denoiser baseline: the best epsilon-MSE a denoiser can reach without the observation.

A policy's diffusion loss only means something against what the action distribution alone
allows. The Bayes-optimal denoiser that sees the noisy chunk ``x_t`` and ``t`` but not the
observation predicts ``eps_hat = (x_t - sqrt(abar_t) E[a_0 | x_t]) / sqrt(1 - abar_t)``, where
the posterior mean over a reference set of action chunks ``{a_i}`` is a softmax of
``-||x_t - sqrt(abar_t) a_i||^2 / (2 (1 - abar_t))`` (the data distribution taken as the
empirical one). Its MSE on held-out chunks (other episodes than the reference set) is the
baseline: a trained policy whose diffusion loss is not well below it has not learned to use
its inputs. For a policy that predicts the clean chunk (``prediction_type='sample'``) the same
posterior mean is the blind denoiser's output, and its MSE against ``a_0`` is the baseline
(``--prediction sample``).

    python -m mla_jax.training.blind_baseline --data DIR [--horizon 8 --num-eval 2048]
"""
from __future__ import annotations

import argparse
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from mla_jax.model.diffusion import DiffusionSchedule, make_schedule


def blind_denoiser_mse(reference: np.ndarray, held_out: np.ndarray, schedule: DiffusionSchedule, *,
                       seed: int = 0, chunk: int = 256, prediction_type: str = "epsilon") -> float:
    """MSE of the posterior-mean denoiser built on ``reference`` f32[N, H*D], evaluated on
    ``held_out`` f32[M, H*D] chunks with ``t ~ U{0..T-1}`` and ``eps ~ N(0, I)`` as in training:
    on the noise (``prediction_type='epsilon'``) or on the clean chunk (``'sample'``)."""
    if prediction_type not in ("epsilon", "sample"):
        raise ValueError(f"prediction_type must be 'epsilon' or 'sample', got {prediction_type!r}")
    ref = jnp.asarray(reference, jnp.float32)
    x0 = jnp.asarray(held_out, jnp.float32)
    if ref.ndim != 2 or x0.ndim != 2 or ref.shape[1] != x0.shape[1]:
        raise ValueError(f"reference {ref.shape} and held_out {x0.shape} must be [N, F] and [M, F]")
    key_t, key_e = jax.random.split(jax.random.PRNGKey(seed))
    t = jax.random.randint(key_t, (x0.shape[0],), 0, schedule.num_train_steps)
    eps = jax.random.normal(key_e, x0.shape)
    ref_sq = jnp.sum(ref * ref, axis=1)

    @jax.jit
    def errors(x0, t, eps):
        s, n = schedule.sqrt_alphas_cumprod[t][:, None], schedule.sqrt_one_minus_alphas_cumprod[t][:, None]
        xt = s * x0 + n * eps
        # -||xt - s a_i||^2 / (2 n^2), dropping the term constant in i
        logits = (s * (xt @ ref.T) - 0.5 * s * s * ref_sq[None]) / (n * n)
        mean = jax.nn.softmax(logits, axis=1) @ ref
        if prediction_type == "sample":
            return jnp.mean(jnp.square(mean - x0), axis=1)
        eps_hat = (xt - s * mean) / n
        return jnp.mean(jnp.square(eps_hat - eps), axis=1)

    out = [errors(x0[i:i + chunk], t[i:i + chunk], eps[i:i + chunk]) for i in range(0, x0.shape[0], chunk)]
    return float(jnp.mean(jnp.concatenate(out)))


def dataset_action_chunks(data_dir: str, horizon: int, num_arms: int = 1, *, privileged: bool = False):
    """Normalized recorded-action chunks f32[S, H*D] and their episode index i32[S], as training sees them."""
    import pathlib

    from mla_jax.data import DataConfig, DatasetConfig, dataset_statistics
    from mla_jax.data import reader, standardize as std
    from mla_jax.data.normalization import normalize
    from mla_jax.data.registry import get_spec
    from mla_jax.data.samples import SampleOptions, anchors_and_actions

    path = pathlib.Path(data_dir)
    name = path.parent.name
    cfg = DataConfig(datasets=(DatasetConfig(name, str(path), action_source="recorded", anchors="all"),),
                     privileged_state=privileged)
    stats = dataset_statistics(cfg)[name]
    spec = get_spec(name)
    opts = SampleOptions(stage="pretrain", image_size=1, num_points=1, num_arms=num_arms, action_horizon=horizon,
                         action_source="recorded", anchors="all")
    builder = reader.open_builder(str(path), name)
    ds = reader.episode_dataset(builder, "train", keys=std.step_keys(spec), seed=0, shuffle=False)
    chunks, episode = [], []
    for i, raw in enumerate(reader.numpy_episodes(ds)):
        ep = std.standardize(raw, name, spec)
        _, actions, mask, _ = anchors_and_actions(ep, opts)
        keep = mask.all(axis=1)  # whole chunks only, so every element is a real action
        chunks.append(normalize(actions[keep], stats.action).reshape(int(keep.sum()), -1))
        episode.append(np.full(int(keep.sum()), i))
    return np.concatenate(chunks).astype(np.float32), np.concatenate(episode)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="an RLDS dataset version dir, e.g. demos/mla_rig_press_stamp/1.0.0")
    p.add_argument("--horizon", type=int, default=8)
    p.add_argument("--num-arms", type=int, default=1)
    p.add_argument("--num-eval", type=int, default=2048, help="held-out chunks evaluated")
    p.add_argument("--held-out-fraction", type=float, default=0.2, help="episodes kept out of the reference set")
    p.add_argument("--timesteps", type=int, default=100)
    p.add_argument("--beta-schedule", default="squaredcos_cap_v2")
    p.add_argument("--prediction", default="epsilon", choices=("epsilon", "sample"),
                   help="the denoiser's target the baseline is measured on (the policy's prediction_type)")
    p.add_argument("--privileged", action="store_true", help="statistics as a privileged_state run computes them")
    args = p.parse_args(argv)
    chunks, episode = dataset_action_chunks(args.data, args.horizon, args.num_arms, privileged=args.privileged)
    num_episodes = int(episode.max()) + 1
    cut = max(1, int(round(num_episodes * (1 - args.held_out_fraction))))
    ref, held = chunks[episode < cut], chunks[episode >= cut]
    rng = np.random.default_rng(0)
    held = held[rng.permutation(len(held))[: args.num_eval]]
    schedule = make_schedule(args.timesteps, args.beta_schedule)
    mse = blind_denoiser_mse(ref, held, schedule, prediction_type=args.prediction)
    print(json.dumps({"data": args.data, "horizon": args.horizon, "reference_chunks": int(len(ref)),
                      "held_out_chunks": int(len(held)), "prediction": args.prediction, "blind_denoiser_mse": mse}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
