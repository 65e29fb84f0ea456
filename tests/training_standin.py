"""A small stand-in for MLAPolicy with the same call signatures and output fields.

Used by the training tests while (or where) the real policy is unavailable: it has every input
path the objective relies on (block features per modality, point-token centres, last hidden
states with a mask, the prediction at the action slots) at a fraction of the compile time. Its ``forward_shared`` (the objective's default training entry)
simply tiles the batch r times through ``__call__``.
"""
import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp


@flax.struct.dataclass
class StandinOutput:
    prediction: jax.Array
    image_features: jax.Array
    point_features: jax.Array
    tactile_features: jax.Array
    point_centers: jax.Array
    last_hidden: jax.Array
    token_mask: jax.Array


class StandinPolicy(nn.Module):
    config: object

    @nn.compact
    def __call__(self, obs, noisy_actions, timesteps):
        cfg = self.config
        d, p = cfg.d_model, cfg.patch_size
        b = obs.image.shape[0]
        s = cfg.image_size
        patches = obs.image.reshape(b, s // p, p, s // p, p, 3).transpose(0, 1, 3, 2, 4, 5)
        img = nn.Dense(d, name="img")(patches.reshape(b, -1, p * p * 3))
        stride = cfg.num_points // cfg.num_point_tokens
        centers = obs.point_cloud[:, ::stride][:, : cfg.num_point_tokens]
        pc = nn.Dense(d, name="pc")(centers)
        tac = nn.Dense(d, name="tac")(obs.tactile)
        text = nn.Embed(cfg.llama.vocab_size, d, name="text")(obs.text_tokens)
        state = nn.Dense(d, name="state")(obs.state)[:, None]
        t = nn.Embed(cfg.num_train_timesteps, d, name="t")(timesteps)[:, None]
        x = nn.Dense(d, name="x")(noisy_actions)
        tokens = jnp.concatenate([pc, img, tac, text, state, t, x], axis=1)
        mask = jnp.concatenate([
            jnp.broadcast_to(obs.point_cloud_present[:, None], pc.shape[:2]),
            jnp.broadcast_to(obs.image_present[:, None], img.shape[:2]),
            jnp.broadcast_to(obs.tactile_present[:, None], tac.shape[:2]),
            obs.text_mask, obs.state_present[:, None], jnp.ones((b, 1 + x.shape[1]), bool)], axis=1)
        tokens = tokens * mask[..., None]
        h1 = nn.gelu(nn.Dense(d, name="block1")(tokens))
        context = jnp.sum(h1 * mask[..., None], 1, keepdims=True) / jnp.sum(mask, 1)[:, None, None]
        h2 = nn.LayerNorm(name="norm")(nn.gelu(nn.Dense(d, name="block2")(h1 + context)))
        tp, ti, a = pc.shape[1], img.shape[1], tac.shape[1]
        h = x.shape[1]
        return StandinOutput(
            prediction=nn.Dense(cfg.action_dim, name="final")(h2[:, -h:]),
            image_features=h1[:, tp:tp + ti], point_features=h1[:, :tp],
            tactile_features=h1[:, tp + ti:tp + ti + a], point_centers=centers,
            last_hidden=h2, token_mask=mask)

    def forward_shared(self, obs, noisy_actions, timesteps):
        """noisy_actions: [B, r, H, D], timesteps: [B, r] -> prediction [B, r, H, D], the rest copy 0's."""
        b, r = timesteps.shape
        copy_major = lambda x: jnp.swapaxes(x, 0, 1).reshape((r * b,) + x.shape[2:])
        tiled = jax.tree.map(lambda x: jnp.concatenate([x] * r, axis=0), obs)
        out = self(tiled, copy_major(noisy_actions), copy_major(timesteps))
        pred = jnp.swapaxes(out.prediction.reshape((r, b) + out.prediction.shape[1:]), 0, 1)
        return out.replace(prediction=pred, **{k: getattr(out, k)[:b] for k in (
            "image_features", "point_features", "tactile_features", "point_centers", "last_hidden", "token_mask")})
