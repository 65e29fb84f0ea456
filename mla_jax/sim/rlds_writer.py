"""Writes the rig's demonstrations as an RLDS dataset (a TFDS directory).

The result is readable with TFDS alone, no import of this package::

    builder = tfds.builder_from_directory("<out_dir>/mla_rig_<task>/1.0.0")
    for episode in builder.as_dataset(split="train"):
        for step in episode["steps"]:
            step["observation"]["image"]  # uint8[H, W, 3]

Layout (one TFDS example is one episode; ``A`` arms, ``H x W`` camera, ``N`` points):

* ``episode_metadata``: ``task`` str, ``seed`` int64, ``success`` bool, ``num_arms`` int32.
* ``steps[t].observation``: ``image`` u8[H, W, 3], ``wrist_image`` u8[H, W, 3] (zeros when the rig
  has no wrist camera; ``info.metadata['wrist_image_present']`` says which), ``depth`` f32[H, W]
  (z-depth in metres, 0 where no hit), ``point_cloud`` f32[N, 3] (world frame), ``tactile``
  f32[A, 12], ``state`` f32[A*7], ``joint_pos`` f32[A*9], ``joint_vel`` f32[A*9],
  ``fingertip_pos`` f32[A, 3], ``intrinsics`` f32[3, 3], ``extrinsics`` f32[4, 4] (world -> camera).
* ``steps[t]``: ``action`` f32[A*7] (the action applied at step t), ``language_instruction`` str,
  ``reward`` f32, ``discount`` f32, ``is_first`` / ``is_last`` / ``is_terminal`` bool.

Datasets are written into a hidden temporary directory beside the target and renamed into
place at the end, so an interrupted run never leaves a half-written dataset behind; the next
write of the same dataset deletes what a killed writer left (``remove_stale_temporaries``).
"""
from __future__ import annotations

import contextlib
import itertools
import json
import os
import re
import shutil
import tempfile
import uuid
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping

import numpy as np

from mla_jax.types import ACTION_DIM_PER_ARM, STATE_DIM_PER_ARM, TACTILE_DIM_PER_ARM

DATASET_VERSION = "1.0.0"
SPLIT = "train"
DATASET_PREFIX = "mla_rig_"

JOINTS_PER_ARM = 9  # 7 arm joints + 2 finger joints

_NAME_RE = re.compile(r"^[a-z][a-z0-9_]*$")


def dataset_name(task: str) -> str:
    """The agreed dataset name for a rig task: ``mla_rig_<task>``."""
    return f"{DATASET_PREFIX}{task}"


OBJECT_POSE_DIM = 7  # per object: world position xyz and orientation quaternion (w, x, y, z)


def observation_layout(image_hw: tuple[int, int], num_arms: int, num_points: int = 1024,
                       num_objects: int = 0) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Per-step observation shapes and dtypes, keyed by feature name (no leading time axis).

    ``num_objects`` > 0 adds ``object_pose`` f32[num_objects * 7]: the task objects' poses, a
    privileged input (no real robot reads it) for policies that bypass perception.
    """
    h, w = _check_hw(image_hw)
    a = _check_arms(num_arms)
    if int(num_points) <= 0:
        raise ValueError(f"num_points must be positive, got {num_points}")
    n = int(num_points)
    return {
        "image": ((h, w, 3), np.dtype(np.uint8)),
        "wrist_image": ((h, w, 3), np.dtype(np.uint8)),
        "depth": ((h, w), np.dtype(np.float32)),
        "point_cloud": ((n, 3), np.dtype(np.float32)),
        "tactile": ((a, TACTILE_DIM_PER_ARM), np.dtype(np.float32)),
        "state": ((a * STATE_DIM_PER_ARM,), np.dtype(np.float32)),
        "joint_pos": ((a * JOINTS_PER_ARM,), np.dtype(np.float32)),
        "joint_vel": ((a * JOINTS_PER_ARM,), np.dtype(np.float32)),
        "fingertip_pos": ((a, 3), np.dtype(np.float32)),
        "intrinsics": ((3, 3), np.dtype(np.float32)),
        "extrinsics": ((4, 4), np.dtype(np.float32)),
        **({"object_pose": ((int(num_objects) * OBJECT_POSE_DIM,), np.dtype(np.float32))} if num_objects else {}),
    }


def rlds_features(image_hw: tuple[int, int], num_arms: int, num_points: int = 1024, num_objects: int = 0):
    """The TFDS ``FeaturesDict`` of one episode (the single definition of the on-disk schema)."""
    import tensorflow_datasets as tfds

    obs = {}
    for key, (shape, dtype) in observation_layout(image_hw, num_arms, num_points, num_objects).items():
        if dtype == np.uint8:
            obs[key] = tfds.features.Image(shape=shape, dtype=np.uint8, encoding_format="png")
        else:
            # zlib keeps large float arrays (depth, points) small on disk; tfds decodes it itself.
            big = int(np.prod(shape)) >= 64
            obs[key] = tfds.features.Tensor(
                shape=shape, dtype=dtype, encoding=tfds.features.Encoding.ZLIB if big else tfds.features.Encoding.NONE
            )
    a = _check_arms(num_arms)
    step = {
        "observation": tfds.features.FeaturesDict(obs),
        "action": tfds.features.Tensor(shape=(a * ACTION_DIM_PER_ARM,), dtype=np.float32),
        "language_instruction": tfds.features.Text(),
        "reward": tfds.features.Scalar(dtype=np.float32),
        "discount": tfds.features.Scalar(dtype=np.float32),
        "is_first": tfds.features.Scalar(dtype=np.bool_),
        "is_last": tfds.features.Scalar(dtype=np.bool_),
        "is_terminal": tfds.features.Scalar(dtype=np.bool_),
    }
    return tfds.features.FeaturesDict(
        {
            "episode_metadata": tfds.features.FeaturesDict(
                {
                    "task": tfds.features.Text(),
                    "seed": tfds.features.Scalar(dtype=np.int64),
                    "success": tfds.features.Scalar(dtype=np.bool_),
                    "num_arms": tfds.features.Scalar(dtype=np.int32),
                }
            ),
            "steps": tfds.features.Dataset(step),
        }
    )


@contextlib.contextmanager
def _tfds_bars_off():
    """TFDS's own preparation bars (splits, examples, shuffling) off for the block, then as before."""
    import tensorflow_datasets as tfds
    from tensorflow_datasets.core.utils import tqdm_utils

    was = getattr(tqdm_utils, "_active", True)
    tfds.disable_progress_bar()
    try:
        yield
    finally:
        tfds.display_progress_bar(was)


def write_rlds_dataset(
    episodes: Iterable[Mapping[str, Any]],
    out_dir: str | os.PathLike,
    name: str,
    *,
    image_hw: tuple[int, int] = (64, 64),
    num_arms: int = 1,
    num_points: int = 1024,
    num_objects: int = 0,
    overwrite: bool = False,
    description: str | None = None,
    final_metadata: Callable[[], Mapping[str, Any]] | None = None,
    **metadata: Any,
) -> Path:
    """Writes episodes as the TFDS/RLDS dataset ``out_dir/name/1.0.0`` and returns that path.

    Each episode is a dict of numpy arrays with a leading time axis ``T``:

    * ``observation``: dict of the keys of ``observation_layout`` with ``[T, ...]`` arrays
      (``wrist_image`` may be omitted: zeros are written and ``wrist_image_present`` is False);
    * ``action``: f32[T, A*7]; ``language_instruction``: str; ``task``: str; ``seed``: int;
      ``success``: bool;
    * optional ``reward`` f32[T] (default: 1 at the last step of a successful episode, else 0),
      ``discount`` f32[T] (default ones), ``is_terminal`` bool[T] (default: last step of a
      successful episode).

    Extra keyword ``metadata`` (JSON-serialisable) is stored in ``info.metadata`` together
    with the layout (``image_hw``, ``num_arms``, ``num_points``, ``num_objects``), episode counts and
    ``wrist_image_present``; ``final_metadata()``, if given, is called once every episode
    has been consumed and its entries are added too (counts a lazy producer only knows at
    the end, such as dropped episodes). Raises ``FileExistsError`` if the dataset exists and not
    ``overwrite``, ``ValueError`` naming the episode and key on malformed input.
    """
    import tensorflow_datasets as tfds
    from tensorflow_datasets.core.dataset_builders.adhoc_builder import AdhocBuilder

    if not _NAME_RE.match(name):
        raise ValueError(f"dataset name must be snake_case ([a-z][a-z0-9_]*), got {name!r}")
    layout = observation_layout(image_hw, num_arms, num_points, num_objects)
    try:
        json.dumps(metadata)
    except TypeError as err:
        raise ValueError(f"metadata must be JSON-serialisable: {err}") from None

    out_dir = Path(out_dir)
    final = out_dir / name / DATASET_VERSION
    if final.exists() and not overwrite:
        raise FileExistsError(f"dataset already exists at {final} (pass overwrite=True to replace it)")
    out_dir.mkdir(parents=True, exist_ok=True)

    episodes = iter(episodes)
    first = next(episodes, None)
    if first is None:
        raise ValueError(f"no episodes were given for dataset {name!r}")
    stats = {"num_episodes": 0, "num_steps": 0, "num_success": 0, "wrist_image_present": None}
    examples = _examples(itertools.chain([first], episodes), layout, int(num_arms), stats)

    class _RigBuilder(AdhocBuilder, skip_registration=True):
        def _info(self):
            info = super()._info()
            info._metadata = _layout_metadata(stats, metadata, image_hw, num_arms, num_points, num_objects)
            return info

    remove_stale_temporaries(Path(out_dir), name)
    tmp_root = Path(tempfile.mkdtemp(prefix=f".{name}.tmp-{os.getpid()}-", dir=out_dir))
    try:
        builder = _RigBuilder(
            name=name,
            version=DATASET_VERSION,
            features=rlds_features(image_hw, num_arms, num_points, num_objects),
            split_datasets={SPLIT: examples},
            data_dir=str(tmp_root),
            description=description or f"MLA rig demonstrations ({name}).",
            disable_shuffling=True,  # keep episodes in generation order (seed order)
        )
        with _tfds_bars_off():  # the caller shows its own progress (make_demos: one bar of episodes)
            builder.download_and_prepare(download_config=tfds.download.DownloadConfig(try_download_gcs=False))
        # The metadata was captured before the generator ran; refresh it with the final counts.
        metadata = with_final_metadata(metadata, final_metadata)
        tfds.core.MetadataDict(_layout_metadata(stats, metadata, image_hw, num_arms, num_points, num_objects)).save_metadata(
            str(tmp_root / name / DATASET_VERSION)
        )
        _move_into_place(tmp_root / name / DATASET_VERSION, final, overwrite)
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
    return final


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def remove_stale_temporaries(out_dir: Path, name: str) -> list[Path]:
    """Deletes the temporary folders that killed writers of dataset ``name`` left in ``out_dir``
    (``.<name>.tmp-<pid>-*`` whose process is gone; a live writer's folder is left alone)."""
    removed = []
    if not out_dir.is_dir():
        return removed
    for tmp in out_dir.glob(f".{name}.tmp-*"):
        m = re.fullmatch(rf"\.{re.escape(name)}\.tmp-(\d+)-.*", tmp.name)
        if tmp.is_dir() and m and not _pid_alive(int(m.group(1))):
            shutil.rmtree(tmp, ignore_errors=True)
            removed.append(tmp)
    return removed


def with_final_metadata(metadata: dict, final_metadata) -> dict:
    """``metadata`` updated with ``final_metadata()`` (when given), checked to be JSON-serialisable."""
    if final_metadata is None:
        return metadata
    metadata = {**metadata, **dict(final_metadata())}
    try:
        json.dumps(metadata)
    except TypeError as err:
        raise ValueError(f"final_metadata() must be JSON-serialisable: {err}") from None
    return metadata


def _layout_metadata(stats, metadata, image_hw, num_arms, num_points, num_objects):
    import tensorflow_datasets as tfds

    return tfds.core.MetadataDict(
        {
            **metadata,
            "image_hw": [int(image_hw[0]), int(image_hw[1])],
            "num_arms": int(num_arms),
            "num_points": int(num_points),
            "num_objects": int(num_objects),
            "num_episodes": stats["num_episodes"],
            "num_steps": stats["num_steps"],
            "num_success": stats["num_success"],
            "wrist_image_present": bool(stats["wrist_image_present"]),
        }
    )


def _move_into_place(src: Path, final: Path, overwrite: bool) -> None:
    """Renames a finished version directory to ``final`` (atomic on one filesystem)."""
    final.parent.mkdir(parents=True, exist_ok=True)
    trash = None
    if final.exists():
        if not overwrite:
            raise FileExistsError(f"dataset already exists at {final} (pass overwrite=True to replace it)")
        trash = final.with_name(f".{final.name}.old-{uuid.uuid4().hex[:8]}")
        os.rename(final, trash)
    os.rename(src, final)
    if trash is not None:
        shutil.rmtree(trash, ignore_errors=True)


def _examples(episodes, layout, num_arms, stats) -> Iterator[tuple[int, dict]]:
    for index, episode in enumerate(episodes):
        example = episode_to_example(episode, layout, num_arms, index=index)
        present = "wrist_image" in episode.get("observation", {})
        if stats["wrist_image_present"] is None:
            stats["wrist_image_present"] = present
        elif stats["wrist_image_present"] != present:
            raise ValueError(f"episode {index}: wrist_image given in some episodes and not in others")
        stats["num_episodes"] += 1
        stats["num_steps"] += len(example["steps"]["action"])
        stats["num_success"] += int(example["episode_metadata"]["success"])
        yield index, example


def episode_to_example(episode: Mapping[str, Any], layout, num_arms: int, *, index: int = 0) -> dict:
    """Validates one numpy episode and converts it to the TFDS example dict (stacked steps)."""
    where = f"episode {index}"
    for key in ("observation", "action", "language_instruction", "task", "seed", "success"):
        if key not in episode:
            raise ValueError(f"{where}: missing key {key!r} (has {sorted(episode)})")
    obs_in = episode["observation"]
    unknown = set(obs_in) - set(layout)
    if unknown:
        raise ValueError(f"{where}: unknown observation keys {sorted(unknown)} (expected {sorted(layout)})")
    action = _as(episode["action"], np.float32, f"{where}: action")
    if action.ndim != 2 or action.shape[1] != num_arms * ACTION_DIM_PER_ARM:
        raise ValueError(f"{where}: action must be f32[T, {num_arms * ACTION_DIM_PER_ARM}], got shape {action.shape}")
    t = action.shape[0]
    if t == 0:
        raise ValueError(f"{where}: episode has no steps")

    obs = {}
    for key, (shape, dtype) in layout.items():
        if key not in obs_in:
            if key == "wrist_image":
                obs[key] = np.zeros((t, *shape), dtype)
                continue
            raise ValueError(f"{where}: missing observation key {key!r}")
        value = _as(obs_in[key], dtype, f"{where}: observation/{key}")
        if value.shape != (t, *shape):
            raise ValueError(f"{where}: observation/{key} must have shape {(t, *shape)}, got {value.shape}")
        if dtype != np.uint8 and not np.all(np.isfinite(value)):
            raise ValueError(f"{where}: observation/{key} contains NaN or inf")
        obs[key] = value
    if not np.all(np.isfinite(action)):
        raise ValueError(f"{where}: action contains NaN or inf")

    success = bool(episode["success"])
    last = np.zeros(t, bool)
    last[-1] = True
    reward = episode.get("reward")
    reward = (last & success).astype(np.float32) if reward is None else _vec(reward, np.float32, t, f"{where}: reward")
    discount = episode.get("discount")
    discount = np.ones(t, np.float32) if discount is None else _vec(discount, np.float32, t, f"{where}: discount")
    terminal = episode.get("is_terminal")
    terminal = (last & success) if terminal is None else _vec(terminal, np.bool_, t, f"{where}: is_terminal")
    instruction = episode["language_instruction"]
    if not isinstance(instruction, str) or not instruction:
        raise ValueError(f"{where}: language_instruction must be a non-empty str, got {instruction!r}")
    first = np.zeros(t, bool)
    first[0] = True
    return {
        "episode_metadata": {
            "task": str(episode["task"]),
            "seed": np.int64(episode["seed"]),
            "success": np.bool_(success),
            "num_arms": np.int32(num_arms),
        },
        "steps": {
            "observation": obs,
            "action": action,
            "language_instruction": [instruction] * t,
            "reward": reward,
            "discount": discount,
            "is_first": first,
            "is_last": last,
            "is_terminal": terminal,
        },
    }


def _as(value, dtype, what: str) -> np.ndarray:
    arr = np.asarray(value)
    if dtype == np.uint8 and arr.dtype != np.uint8:
        raise ValueError(f"{what} must be uint8, got {arr.dtype}")
    if dtype == np.float32 and not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"{what} must be a float array, got {arr.dtype}")
    return arr.astype(dtype, copy=False)


def _vec(value, dtype, t: int, what: str) -> np.ndarray:
    arr = np.asarray(value).astype(dtype)
    if arr.shape != (t,):
        raise ValueError(f"{what} must have shape {(t,)}, got {arr.shape}")
    return arr


def _check_hw(image_hw) -> tuple[int, int]:
    try:
        h, w = (int(x) for x in image_hw)
    except (TypeError, ValueError):
        raise ValueError(f"image_hw must be a pair (H, W), got {image_hw!r}") from None
    if h <= 0 or w <= 0:
        raise ValueError(f"image_hw must be positive, got {image_hw!r}")
    return h, w


def _check_arms(num_arms) -> int:
    if int(num_arms) not in (1, 2):
        raise ValueError(f"num_arms must be 1 or 2, got {num_arms!r}")
    return int(num_arms)
