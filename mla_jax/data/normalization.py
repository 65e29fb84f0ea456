"""Bounds normalization of actions and states, and its JSON cache.

``normalize``: ``a_n = clip(2 (a - low) / (high - low + 1e-8) - 1, -1, 1)`` on the normalized
dims; the gripper dims (index 6 of every 7) pass through untouched. ``unnormalize`` inverts it
on [-1, 1] (inputs are clipped first, as the policy's samples can overshoot).

The range ``[low, high]`` (``Bounds.low``/``Bounds.high``) depends on the quantity:

* actions: ``[q01, q99]`` (``rule="quantile"``, the paper's): the rare large deltas saturate at
  +-1; or the data's ``[min, max]`` (``rule="minmax"``, margin 0) where there are no outliers to
  clip (the rig's scripted demonstrations, ``DatasetSpec.default_action_bounds``);
* states: the data's ``[min, max]`` widened by ``STATE_MARGIN`` of its width on each side
  (``rule="minmax"``): a state's extremes are real poses, not outliers (the rig's home pose,
  where every episode starts, is the highest and farthest tcp position of the data), so no
  state seen in the data is clipped and every one maps inside
  ``[-1 / (1 + 2 m), 1 / (1 + 2 m)]`` = [-0.83, 0.83], leaving room for a policy that strays
  a little beyond the demonstrations.

Either range is at least ``MIN_RANGE`` wide (centred on the data's): every standardized action
and state is metres, radians or a [0, 1] gripper value, and a dimension that varies by less
than a centimetre or 0.6 degrees over a whole dataset (the rig's roll/pitch deltas, a sheet of
paper's height) carries no task information; stretching it to [-1, 1] would only feed the
policy amplified float noise and make it spend capacity predicting that noise.
Bounds saved before ``low``/``high`` existed read back as ``[q01, q99]``, as they were used.

Statistics are computed once per dataset over the transformed actions/states the model sees
and cached as ``<cache_dir>/<dataset>_<key>.json``, where the key hashes the dataset path,
its TFDS version, the transform config and a fingerprint of the dataset's files
(``dataset_fingerprint``: names, sizes and modification times of the files in the version
directory plus a hash of ``dataset_info.json``'s contents), so a dataset regenerated at the same
path gets fresh statistics instead of the stale ones; ``save_stats``/``load_stats`` write and read a
``{dataset name: DatasetStatistics}`` file that travels with a checkpoint, in OpenVLA's
``dataset_statistics.json`` layout (plus each bound's ``low``/``high``); ``load_stats`` also reads
OpenVLA's own files and openpi's ``norm_stats.json`` (``DatasetStatistics.to_openpi`` writes it).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import pathlib
from typing import Any, Dict, Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np

from mla_jax.types import ACTION_DIM_PER_ARM

log = logging.getLogger(__name__)

EPS = 1e-8
STATE_MARGIN = 0.1  # fraction of the data's range added below its min and above its max (states)
MIN_RANGE = 0.01  # narrowest normalized range (metres or radians); see the module docstring
RULES = ("quantile", "minmax")


@dataclasses.dataclass(frozen=True)
class Bounds:
    """Per-dimension statistics of one quantity (all f32[D]); ``mask`` True = normalized.

    ``low``/``high``: the range ``normalize`` maps to [-1, 1] (None: ``q01``/``q99``).
    """

    q01: np.ndarray
    q99: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    mask: np.ndarray
    min: Optional[np.ndarray] = None  # None only for statistics imported from openpi (which has none)
    max: Optional[np.ndarray] = None
    low: Optional[np.ndarray] = None
    high: Optional[np.ndarray] = None

    @property
    def lo(self) -> np.ndarray:
        return self.q01 if self.low is None else self.low

    @property
    def hi(self) -> np.ndarray:
        return self.q99 if self.high is None else self.high

    @classmethod
    def from_samples(
        cls, x: np.ndarray, mask: Optional[np.ndarray] = None, *, rule: str = "quantile", margin: float = STATE_MARGIN,
        min_range: float = MIN_RANGE,
    ) -> "Bounds":
        """x: f32[N, D] samples (N >= 1). mask: bool[D], default: every 7th dim (gripper) kept.

        rule: "quantile" normalizes over [q01, q99]; "minmax" over [min - margin w, max + margin w]
        with w = max - min (``margin`` is used by "minmax" only; a dimension constant in the data
        gets [value - 1, value + 1], so it maps to 0).
        """
        if rule not in RULES:
            raise ValueError(f"Bounds rule must be one of {RULES}, got {rule!r}")
        x = np.asarray(x, np.float64)
        if x.ndim != 2 or x.shape[0] == 0:
            raise ValueError(f"Bounds.from_samples needs f32[N>=1, D], got shape {x.shape}")
        if mask is None:
            mask = gripper_mask(x.shape[1])
        f = lambda v: np.asarray(v, np.float32)
        lo, hi = x.min(0), x.max(0)
        q01, q99 = np.quantile(x, 0.01, axis=0), np.quantile(x, 0.99, axis=0)
        if rule == "minmax":
            width = hi - lo
            # A dimension constant in the data gets a unit half-width around its value (it maps to 0).
            pad = np.where(width > 1e-6, margin * width, 1.0)
            low, high = lo - pad, hi + pad
        else:
            low, high = q01, q99
        # no range narrower than min_range, centred where the data is
        centre, half = 0.5 * (low + high), 0.5 * np.maximum(high - low, min_range)
        low, high = f(centre - half), f(centre + half)
        return cls(
            q01=f(q01), q99=f(q99),
            mean=f(x.mean(0)), std=f(x.std(0)), min=f(lo), max=f(hi),
            mask=np.asarray(mask, bool), low=low, high=high,
        )

    def to_json(self) -> Dict[str, Any]:
        return {k: np.asarray(v).tolist() for k, v in dataclasses.asdict(self).items() if v is not None}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> "Bounds":
        """Our JSON, or OpenVLA's / openpi's per-key statistics: ``mask`` defaults to
        ``gripper_mask`` (OpenVLA's proprio and openpi's files have none), min/max/low/high to None."""
        optional = ("low", "high", "min", "max", "mask")
        missing = [f.name for f in dataclasses.fields(cls) if f.name not in d and f.name not in optional]
        if missing:
            raise KeyError(f"normalization bounds lack keys {missing}")
        values = {f.name: np.asarray(d[f.name], bool if f.name == "mask" else np.float32)
                  for f in dataclasses.fields(cls) if d.get(f.name) is not None}
        values.setdefault("mask", gripper_mask(values["q01"].shape[-1]))
        return cls(**values)


@dataclasses.dataclass(frozen=True)
class DatasetStatistics:
    action: Bounds
    state: Optional[Bounds]
    num_transitions: int
    num_episodes: int
    cache_key: str = ""

    def to_json(self) -> Dict[str, Any]:
        """OpenVLA's ``dataset_statistics.json`` entry (action, proprio, num_transitions,
        num_trajectories), plus our own keys: each bound's ``low``/``high`` (the range the policy
        maps to [-1, 1]: a reader that normalizes over q01/q99 must use these instead when they
        differ) and the cache key."""
        return {
            "action": self.action.to_json(),
            "proprio": None if self.state is None else self.state.to_json(),
            "num_transitions": int(self.num_transitions),
            "num_trajectories": int(self.num_episodes),
            "cache_key": self.cache_key,
        }

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> "DatasetStatistics":
        """Reads ``to_json``'s form, OpenVLA's files and our earlier form ('state', 'num_episodes')."""
        state = d.get("proprio", d.get("state"))
        return cls(
            action=Bounds.from_json(d["action"]),
            state=None if state is None else Bounds.from_json(state),
            num_transitions=int(d["num_transitions"]),
            num_episodes=int(d["num_trajectories"] if "num_trajectories" in d else d["num_episodes"]),
            cache_key=str(d.get("cache_key", "")),
        )

    def to_openpi(self) -> Dict[str, Any]:
        """openpi's ``norm_stats.json``: ``{"norm_stats": {"state": {mean, std, q01, q99}, "actions": ...}}``.

        openpi normalizes over q01/q99 (or mean/std); for bounds whose range is another
        (``low``/``high``, e.g. the rig's min/max actions) q01/q99 here are that range, so an
        openpi client maps the policy's [-1, 1] outputs back exactly as we do.
        """
        def one(b: Bounds) -> Dict[str, Any]:
            return {"mean": b.mean.tolist(), "std": b.std.tolist(), "q01": b.lo.tolist(), "q99": b.hi.tolist()}

        stats = {"actions": one(self.action)}
        if self.state is not None:
            stats["state"] = one(self.state)
        return {"norm_stats": stats}

    @classmethod
    def from_openpi(cls, d: Mapping[str, Any]) -> "DatasetStatistics":
        """``to_openpi``'s form or an openpi ``norm_stats.json`` (transition counts unknown: 0)."""
        stats = d["norm_stats"]
        return cls(action=Bounds.from_json(stats["actions"]),
                   state=None if stats.get("state") is None else Bounds.from_json(stats["state"]),
                   num_transitions=0, num_episodes=0)


def gripper_mask(dim: int) -> np.ndarray:
    """bool[D]: False at every arm's gripper (index 6 of each 7), True elsewhere."""
    mask = np.ones(dim, bool)
    if dim % ACTION_DIM_PER_ARM == 0:
        mask[ACTION_DIM_PER_ARM - 1 :: ACTION_DIM_PER_ARM] = False
    return mask


def _array_module(x):
    """jnp for jax arrays (so the closed-loop evaluator can normalize inside jit), else numpy."""
    return jnp if isinstance(x, jax.Array) else np


def normalize(x: np.ndarray, bounds: Bounds) -> np.ndarray:
    """x: f32[..., D] -> f32[..., D] in [-1, 1] on masked dims, untouched elsewhere.

    numpy in, numpy out; a jax array (traced or not) gives a jax array.
    """
    _check_dim(x, bounds)
    xp = _array_module(x)
    scaled = 2.0 * (x - bounds.lo) / (bounds.hi - bounds.lo + EPS) - 1.0
    return xp.where(bounds.mask, xp.clip(scaled, -1.0, 1.0), x).astype(np.float32)


def unnormalize(x: np.ndarray, bounds: Bounds) -> np.ndarray:
    """Inverse of ``normalize`` (exact for values that were inside [low, high])."""
    _check_dim(x, bounds)
    xp = _array_module(x)
    value = 0.5 * (xp.clip(x, -1.0, 1.0) + 1.0) * (bounds.hi - bounds.lo + EPS) + bounds.lo
    return xp.where(bounds.mask, value, x).astype(np.float32)


def _check_dim(x: np.ndarray, bounds: Bounds) -> None:
    if np.shape(x)[-1] != bounds.q01.shape[0]:
        raise ValueError(f"normalization: last dim {np.shape(x)[-1]} != statistics dim {bounds.q01.shape[0]}")


def dataset_fingerprint(dataset_path) -> str:
    """A cheap hash of a TFDS version directory's contents (no shard is read).

    Covers every regular file directly in the directory (the TFRecord shards, ``features.json``,
    ``dataset_info.json``): its name, size and modification time (ns), plus the SHA-256 of
    ``dataset_info.json`` itself (which records each shard's length), so rewriting a dataset at
    the same path changes it even when the file sizes happen to agree. "" for a missing directory.
    """
    p = pathlib.Path(dataset_path)
    if not p.is_dir():
        return ""
    h = hashlib.sha256()
    for f in sorted(p.iterdir(), key=lambda f: f.name):
        if not f.is_file():
            continue
        st = f.stat()
        h.update(f"{f.name}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    info = p / "dataset_info.json"
    if info.is_file():
        h.update(hashlib.sha256(info.read_bytes()).digest())
    return h.hexdigest()[:16]


def cache_key(dataset_path: str, version: str, transform: Mapping[str, Any], fingerprint: str = "") -> str:
    """A stable hash of what the statistics depend on (``fingerprint``: ``dataset_fingerprint``)."""
    payload = json.dumps(
        {"path": os.path.abspath(str(dataset_path)), "version": str(version), "transform": transform,
         "files": str(fingerprint)},
        sort_keys=True, default=str,
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def default_cache_dir() -> pathlib.Path:
    return pathlib.Path(os.environ.get("MLA_JAX_DATA_CACHE", pathlib.Path.home() / ".cache" / "mla_jax" / "data_stats"))


def read_cached(cache_dir: pathlib.Path, name: str, key: str) -> Optional[DatasetStatistics]:
    """The cached statistics, or None when absent or unreadable (a damaged cache file is a miss,
    with a warning: the statistics are recomputed and the file rewritten)."""
    path = pathlib.Path(cache_dir) / f"{name}_{key}.json"
    if not path.exists():
        return None
    try:
        return DatasetStatistics.from_json(json.loads(path.read_text()))
    except (OSError, ValueError, KeyError, TypeError) as error:
        log.warning("statistics cache file %s is unreadable (%s); recomputing", path, error)
        return None


def write_cached(cache_dir: pathlib.Path, name: str, stats: DatasetStatistics) -> pathlib.Path:
    cache_dir = pathlib.Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    path = cache_dir / f"{name}_{stats.cache_key}.json"
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(stats.to_json()))
    tmp.replace(path)  # atomic, so concurrent readers never see half a file
    return path


def save_stats(path, stats: Mapping[str, DatasetStatistics]) -> None:
    """Writes ``{dataset name: statistics}`` as JSON (e.g. beside a checkpoint)."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({name: s.to_json() for name, s in stats.items()}, indent=1))


def load_stats(path) -> Dict[str, DatasetStatistics]:
    """Reads ``save_stats``'s files, OpenVLA's ``dataset_statistics.json`` ({dataset: ...}) and
    openpi's ``norm_stats.json`` (one dataset, named by its folder: ``assets/<name>/norm_stats.json``)."""
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"dataset statistics file {path} does not exist")
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not JSON ({e})") from e
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: expected a JSON object {{dataset: statistics}}, got {type(raw).__name__}")
    try:
        if "norm_stats" in raw:
            return {path.parent.name: DatasetStatistics.from_openpi(raw)}
        return {name: DatasetStatistics.from_json(d) for name, d in raw.items()}
    except (KeyError, TypeError, AttributeError) as e:
        raise ValueError(f"{path}: malformed dataset statistics ({type(e).__name__}: {e})") from e
