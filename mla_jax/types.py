"""The one observation/batch schema shared by the data pipeline, the rig and the model.

Conventions (every producer and consumer follows these):

* Arrays carry a leading batch axis ``B``. ``A`` is the number of arms (1 or 2).
* ``image`` is RGB float32 in [0, 1], shape ``[B, H, W, 3]`` (the model's main camera).
* ``wrist_image`` is the camera on arm 0's hand, as ``image`` (``[B, H, W, 3]`` at the model's
  ``image_size``), for policies whose ``modalities`` list ``'wrist_image'``; a batch for a
  policy without it may carry a ``[B, 1, 1, 3]`` zero placeholder (always absent).
* ``point_cloud`` is float32 ``[B, N, 3]`` in the world frame, metres (N = 1024 by default).
* ``tactile`` is float32 ``[B, A, 12]``: per arm two fingertip sensors (left pad, then right
  pad), 6 values each, layout ``[F_n, F_t, cos(theta), sin(theta), F_t1, F_t2]`` in newtons
  (see ``mla_jax.sim.tactile`` for the frame); the model sees it already scaled.
* ``state`` is float32 ``[B, S]``: per arm end-effector xyz (3), Euler rpy (3), gripper (1),
  normalized by the dataset statistics (gripper untouched); arms concatenated.
* ``text_tokens`` int32 ``[B, L]`` with ``text_mask`` bool ``[B, L]`` (True = real token),
  right-padded, BOS not included (the policy adds it).
* Cameras use the OpenCV pinhole convention: ``intrinsics`` ``[B, 3, 3]`` maps camera-frame
  points (x right, y down, z forward) to pixels ``(u, v)`` with ``u`` along the image width
  (column) and ``v`` along the height (row); ``extrinsics`` ``[B, 4, 4]`` is world -> camera.
  Intrinsics are for the resolution of ``image`` as stored in the batch.
* ``fingertip_pos`` float32 ``[B, A, 3]`` world-frame midpoint of each arm's two pads, used for
  the tactile-image / tactile-point-cloud contrastive positives.
* ``*_present`` bool ``[B]`` says whether a modality exists for a sample; when False its
  values are zeros and the model uses zero tokens with a mask (the paper's reserved tokens).

Actions are ``[B, H, D]`` with D = 7 per arm (delta xyz, delta Euler rpy, gripper in [0, 1]),
normalized to [-1, 1] by q01/q99 bounds (gripper untouched), ``action_mask`` ``[B, H]`` False
past an episode's end.
"""
from __future__ import annotations

from typing import Optional

import flax.struct
import jax
import jax.numpy as jnp

ACTION_DIM_PER_ARM = 7
STATE_DIM_PER_ARM = 7
TACTILE_DIM_PER_ARM = 12


@flax.struct.dataclass
class Observation:
    image: jax.Array  # f32[B, H, W, 3] in [0, 1]
    wrist_image: jax.Array  # f32[B, H, W, 3] in [0, 1] (or the [B, 1, 1, 3] absent placeholder)
    point_cloud: jax.Array  # f32[B, N, 3] world frame
    tactile: jax.Array  # f32[B, A, 12]
    state: jax.Array  # f32[B, S]
    text_tokens: jax.Array  # i32[B, L]
    text_mask: jax.Array  # bool[B, L]
    intrinsics: jax.Array  # f32[B, 3, 3]
    extrinsics: jax.Array  # f32[B, 4, 4] world -> camera
    fingertip_pos: jax.Array  # f32[B, A, 3]
    image_present: jax.Array  # bool[B]
    wrist_image_present: jax.Array  # bool[B]
    point_cloud_present: jax.Array  # bool[B]
    tactile_present: jax.Array  # bool[B]
    state_present: jax.Array  # bool[B]

    @property
    def batch_size(self) -> int:
        return self.image.shape[0]

    def keep_only(self, inputs) -> "Observation":
        """This observation with the modalities not named in ``inputs`` marked absent (zeros and
        mask: the paper's reserved tokens). How a training stage withholds an input, and how the
        evaluator withholds the same one from a policy trained without it."""
        changes = {}
        for name in MODALITY_FLAGS:
            if name not in inputs:
                changes[name] = jnp.zeros_like(getattr(self, name))
                changes[MODALITY_FLAGS[name]] = jnp.zeros_like(getattr(self, MODALITY_FLAGS[name]))
        return self.replace(**changes) if changes else self


# observation field -> its presence flag (a modality's name is the field its tokenizer reads)
MODALITY_FLAGS = {
    "image": "image_present",
    "wrist_image": "wrist_image_present",
    "point_cloud": "point_cloud_present",
    "tactile": "tactile_present",
    "state": "state_present",
}


@flax.struct.dataclass
class FutureTargets:
    """The next keyframe's observation, for the post-training future-prediction losses."""

    image: jax.Array  # f32[B, H, W, 3] in [0, 1]
    foreground: jax.Array  # bool[B, H, W] (all True where depth is absent)
    point_cloud: jax.Array  # f32[B, N, 3]
    tactile: jax.Array  # f32[B, A, 12]
    present: jax.Array  # bool[B]


@flax.struct.dataclass
class Batch:
    observation: Observation
    actions: jax.Array  # f32[B, H, D] normalized
    action_mask: jax.Array  # bool[B, H]
    future: Optional[FutureTargets] = None


def empty_observation(
    batch_size: int,
    *,
    image_size: int = 224,
    num_points: int = 1024,
    num_arms: int = 1,
    state_dim: int = STATE_DIM_PER_ARM,
    text_len: int = 32,
) -> Observation:
    """An all-absent observation of the given shapes (zeros, every ``*_present`` False)."""
    b = batch_size
    eye = jnp.broadcast_to(jnp.eye(3, dtype=jnp.float32), (b, 3, 3))
    return Observation(
        image=jnp.zeros((b, image_size, image_size, 3), jnp.float32),
        wrist_image=jnp.zeros((b, image_size, image_size, 3), jnp.float32),
        point_cloud=jnp.zeros((b, num_points, 3), jnp.float32),
        tactile=jnp.zeros((b, num_arms, TACTILE_DIM_PER_ARM), jnp.float32),
        state=jnp.zeros((b, state_dim), jnp.float32),
        text_tokens=jnp.zeros((b, text_len), jnp.int32),
        text_mask=jnp.zeros((b, text_len), bool),
        intrinsics=eye,
        extrinsics=jnp.broadcast_to(jnp.eye(4, dtype=jnp.float32), (b, 4, 4)),
        fingertip_pos=jnp.zeros((b, num_arms, 3), jnp.float32),
        image_present=jnp.zeros((b,), bool),
        wrist_image_present=jnp.zeros((b,), bool),
        point_cloud_present=jnp.zeros((b,), bool),
        tactile_present=jnp.zeros((b,), bool),
        state_present=jnp.zeros((b,), bool),
    )
