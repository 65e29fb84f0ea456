"""Tiny synthetic episodes in the rig's RLDS schema, with keyframes known by construction.

Used by the tests and the benchmark where no recorded rig dataset is at hand. Each episode
is a scripted trajectory over a table (z = 0) with a box (top at ``BOX_HEIGHT``), seen by a
camera ``CAMERA_HEIGHT`` above the table looking straight down:

* frames [0, stop[0]): the arm moves (joint velocity 0.5 rad/s, xyz advancing each frame; the
  step into ``stop[0]`` is a short one, as the rig's servoed experts arrive at a waypoint);
* frames [stop[0], stop[1]): the arm rests (joint velocity 0) -> a 'stopped' keyframe (both
  the 'peract' rule, from the joint velocities, and the 'rig' rule, from the state);
* the action of frame ``grip_frame - 1`` commands the gripper from 1 to 0 -> a 'gripper change'
  keyframe; from ``grip_frame`` on the state's gripper is closed and the pads read a steady
  grip force (``GRIP_FORCE``; before that, sensor noise only): a 'rig' contact keyframe at
  ``grip_frame``, which the 'rig' rule keeps instead of ``grip_frame - 1`` (min_gap 2);
* the last frame -> a keyframe.

Frame t's image is one flat colour, ``frame_color(t, seed)``, so a target image tells which
frame it came from. Depth is exact for the scene, so the foreground (box) pixels are known.
Episodes come in the layout of ``mla_jax.sim.rlds_writer.write_rlds_dataset`` (arrays with a
leading time axis), which ``write_rig_dataset`` uses to store them.
"""
from __future__ import annotations

import pathlib
from typing import Dict, List, Optional

import numpy as np

CAMERA_HEIGHT = 1.0
BOX_HEIGHT = 0.1
BOX_HALF = 0.1  # metres, box footprint centred under the camera
FOCAL_PER_PIXEL = 2.5  # focal length in pixels per image pixel (f = 2.5 * image size)
GRIP_FORCE = 3.0  # newtons on each pad once the gripper has closed
TACTILE_NOISE = 0.05  # newtons of sensor noise
ARRIVAL_STEP = 0.2  # the step into a stop, as a fraction of a full step


def camera(image_size: int):
    """Intrinsics f32[3, 3] (centred, corner-origin pixels) and world -> camera f32[4, 4]."""
    f = FOCAL_PER_PIXEL * image_size
    c = image_size / 2.0
    k = np.array([[f, 0, c], [0, f, c], [0, 0, 1]], np.float32)
    e = np.eye(4, dtype=np.float32)
    e[:3, :3] = np.diag([1.0, -1.0, -1.0])  # camera x = world x, y = -world y, z = -world z
    e[:3, 3] = [0.0, 0.0, CAMERA_HEIGHT]
    return k, e


def box_mask(image_size: int) -> np.ndarray:
    """bool[H, W]: pixels whose centre ray hits the box top."""
    k, _ = camera(image_size)
    z = CAMERA_HEIGHT - BOX_HEIGHT
    centres = np.arange(image_size) + 0.5
    x = (centres - k[0, 2]) * z / k[0, 0]
    y = -(centres - k[1, 2]) * z / k[1, 1]
    return (np.abs(y) <= BOX_HALF)[:, None] & (np.abs(x) <= BOX_HALF)[None, :]


def frame_color(t: int, seed: int = 0) -> int:
    return (8 * t + 5 * seed) % 256


def episode(
    num_frames: int = 16,
    *,
    num_arms: int = 1,
    image_size: int = 16,
    stop: tuple = (5, 8),
    grip_frame: int = 11,
    num_points: int = 64,
    seed: int = 0,
    instruction: str = "push the box",
) -> Dict:
    """One synthetic episode ({'observation': {key: [T, ...]}, 'action': [T, A*7], ...})."""
    rng = np.random.default_rng(seed)
    t = np.arange(num_frames)
    moving = ~((t >= stop[0]) & (t < stop[1]))
    speed = 1.0 + 0.25 * (seed % 4)  # episodes differ, so statistics have spread
    k, e = camera(image_size)
    depth = np.full((image_size, image_size), CAMERA_HEIGHT, np.float32)
    depth[box_mask(image_size)] = CAMERA_HEIGHT - BOX_HEIGHT
    cloud = np.concatenate([rng.uniform(-0.3, 0.3, (num_points, 2)), np.zeros((num_points, 1))], 1)
    obs = {k_: [] for k_ in ("image", "depth", "point_cloud", "tactile", "state", "joint_pos", "joint_vel",
                             "fingertip_pos", "intrinsics", "extrinsics")}
    actions = []
    xyz = np.zeros((num_arms, 3))
    rpy = np.tile([np.pi - 0.02, 0.0, 0.0], (num_arms, 1))
    for i in range(num_frames):
        grip = 1.0 if i < grip_frame else 0.0
        step = moving[i] and i + 1 < num_frames
        scale = speed * (ARRIVAL_STEP if i + 1 == stop[0] else 1.0)
        d_xyz = scale * np.array([0.01, 0.0, -0.005]) if step else np.zeros(3)
        d_rpy = scale * np.array([0.01, 0.0, 0.02]) if step else np.zeros(3)
        next_grip = 1.0 if i + 1 < grip_frame else 0.0
        qvel = np.zeros((num_arms, 9))
        qvel[:, :7] = 0.5 if moving[i] else 0.0
        obs["image"].append(np.full((image_size, image_size, 3), frame_color(i, seed), np.uint8))
        obs["depth"].append(depth)
        obs["point_cloud"].append(cloud + 0.001 * i)
        tactile = rng.normal(size=(num_arms, 12)) * TACTILE_NOISE
        tactile[:, [0, 6]] += GRIP_FORCE * (1 - grip)  # the pads' normal forces (mla_jax.types layout)
        obs["tactile"].append(tactile)
        obs["state"].append(np.concatenate([xyz, rpy, np.full((num_arms, 1), grip)], 1).reshape(-1))
        obs["joint_pos"].append(rng.normal(size=(num_arms * 9,)))
        obs["joint_vel"].append(qvel.reshape(-1))
        obs["fingertip_pos"].append(xyz.copy())
        obs["intrinsics"].append(k)
        obs["extrinsics"].append(e)
        actions.append(np.concatenate([np.tile(d_xyz, (num_arms, 1)), np.tile(d_rpy, (num_arms, 1)),
                                       np.full((num_arms, 1), next_grip)], 1).reshape(-1))
        xyz = xyz + d_xyz
        rpy = (rpy + d_rpy + np.pi) % (2 * np.pi) - np.pi  # stored wrapped, like the rig's Euler angles
    stacked = {k_: np.stack(v).astype(np.uint8 if k_ == "image" else np.float32) for k_, v in obs.items()}
    return {
        "observation": stacked,
        "action": np.stack(actions).astype(np.float32),
        "language_instruction": instruction,
        "task": instruction,
        "seed": seed,
        "success": True,
    }


def write_rig_dataset(
    data_dir,
    task: str = "push",
    *,
    episodes: Optional[List[Dict]] = None,
    num_episodes: int = 4,
    num_arms: int = 1,
    image_size: int = 16,
    num_points: int = 64,
    **episode_kwargs,
) -> pathlib.Path:
    """Writes ``<data_dir>/mla_rig_<task>/1.0.0`` with the rig's writer; returns that directory."""
    from mla_jax.sim.rlds_writer import dataset_name, write_rlds_dataset

    if episodes is None:
        episodes = [episode(num_arms=num_arms, image_size=image_size, num_points=num_points, seed=i,
                            instruction=f"{task} episode {i}", **episode_kwargs) for i in range(num_episodes)]
    return write_rlds_dataset(episodes, data_dir, dataset_name(task), image_hw=(image_size, image_size),
                              num_arms=num_arms, num_points=num_points)
