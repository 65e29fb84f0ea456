"""Keyframe discovery on a whole episode (pure numpy), and its match against reference events.

The 'peract' rule follows PerAct's ``keypoint_discovery`` (as used by Lift3D and MLA for
RLBench): frame ``i > 0`` is a keyframe when

* the binarized gripper signal changed from frame ``i - 1`` (any arm), or
* ``i`` is the last frame, or
* the robot stopped: every joint velocity is within ``stopping_delta`` of zero, no stop was
  taken in the previous ``stop_buffer`` frames, ``i`` is not the second-to-last frame and the
  gripper is unchanged over frames ``i - 2 .. i + 1``.

Keyframes closer than ``min_gap`` frames are then merged by dropping the earlier one (PerAct
does this for its last pair only; doing it everywhere keeps one keyframe per pause). The
'dense' mode makes every frame after the first a keyframe (the 'adjacent frames' ablation).

The 'rig' rule is for demonstrations whose joint velocities never look stopped: our rig's
position servos settle inside each 100 ms control step, so at observation time |qvel| stays
below 0.1 rad/s while the hand moves 3 cm per step, and PerAct's 'stopped' test fires every
``stop_buffer + 1`` frames. It reads the end effector's motion from the state instead: frame
``i > 0`` is a keyframe when

* the gripper command starts changing at ``i`` (``|g[i] - g[i-1]| > gripper_delta`` after a
  frame without change), or a ramp of changes (two frames or more) has just ended (changed at
  ``i - 1``, not at ``i``: a squeeze closing step by step has settled), any arm;
* an arm's hand comes to rest at ``i``: it moved less than ``rest_speed`` (and turned less than
  ``rest_rot_speed``) from frame ``i - 1``, and it was moving (more than ``move_speed`` or
  ``move_rot_speed`` in one frame) since its last rest; or, with ``slowdown``, it slowed down
  sharply while moving (its motion, in units of the moving thresholds, fell below ``slowdown``
  times that of the frame before): a waypoint the hand passes through without stopping, which
  the experts' segments end with (a last step shorter than the exit tolerance, then the next
  segment at another speed);
* a contact event: an arm's tactile normal force (max over its pads) rises to ``contact_force``
  or falls below ``contact_release * contact_force`` and stays there for ``contact_frames``
  frames (the event is the first of them); the same for the shear magnitude with
  ``shear_force`` (pressing or dragging with a held object; the debounce ignores the one-frame
  inertial shear spikes of a held object being turned);
* ``i`` is the last frame;

then merged with ``min_gap`` as above. The frame index convention is the data's: frame ``i``'s
state is observed before action ``i``, its gripper value is the command of action ``i``.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from mla_jax.data.actions import wrap_angle
from mla_jax.data.config import KeyframeConfig


def discover_keyframes(
    gripper: np.ndarray,
    joint_vel: Optional[np.ndarray] = None,
    config: KeyframeConfig = KeyframeConfig(),
    *,
    state: Optional[np.ndarray] = None,
    tactile: Optional[np.ndarray] = None,
) -> np.ndarray:
    """Keyframe indices of one episode.

    Args:
      gripper: f32[T] or f32[T, A] gripper signal (opening or command, any monotone scale);
        'peract' binarizes it at ``config.gripper_threshold``, 'rig' looks at its changes.
      joint_vel: f32[T, J] joint velocities, or None (then the 'stopped' rule never fires);
        read by 'peract' only.
      config: the rule (``mode`` None: 'peract').
      state: f32[T, S] with S >= A*7, per arm xyz, rpy, gripper first (a privileged state's
        appended object poses are ignored); read by 'rig' only (None: no rest events).
      tactile: f32[T, A, 12] (``mla_jax.types`` layout); read by 'rig' only (None: no
        contact events).

    Returns:
      i64[K] increasing frame indices in [1, T - 1]; the last frame is always included
      (empty only when T == 1).
    """
    gripper = np.asarray(gripper)
    if gripper.ndim == 1:
        gripper = gripper[:, None]
    if gripper.ndim != 2:
        raise ValueError(f"gripper must be f32[T] or f32[T, A], got shape {gripper.shape}")
    num_frames = gripper.shape[0]
    if joint_vel is not None:
        joint_vel = np.asarray(joint_vel)
        if joint_vel.ndim != 2 or joint_vel.shape[0] != num_frames:
            raise ValueError(f"joint_vel must be f32[T={num_frames}, J], got shape {joint_vel.shape}")
    if num_frames <= 1:
        return np.zeros((0,), np.int64)
    if config.mode == "dense":
        return np.arange(1, num_frames, dtype=np.int64)
    if config.mode == "rig":
        return merge_close_keyframes(np.flatnonzero(rig_events(gripper, state, tactile, config)), config.min_gap)

    closed = gripper > config.gripper_threshold
    changed = np.zeros(num_frames, bool)
    changed[1:] = np.any(closed[1:] != closed[:-1], axis=1)
    if joint_vel is not None:
        small = np.all(np.abs(joint_vel) <= config.stopping_delta, axis=1)
    else:
        small = np.zeros(num_frames, bool)

    def same_gripper(a: int, b: int) -> bool:
        a, b = max(a, 0), min(b, num_frames - 1)
        return bool(np.all(closed[a : b + 1] == closed[a]))

    keyframes = []
    stopped_buffer = 0
    for i in range(num_frames):
        stopped = (
            stopped_buffer <= 0
            and small[i]
            and i < num_frames - 2
            and same_gripper(i - 2, i + 1)
        )
        stopped_buffer = config.stop_buffer if stopped else stopped_buffer - 1
        if i != 0 and (changed[i] or i == num_frames - 1 or stopped):
            keyframes.append(i)
    return merge_close_keyframes(np.asarray(keyframes, np.int64), config.min_gap)


def rig_events(
    gripper: np.ndarray,
    state: Optional[np.ndarray],
    tactile: Optional[np.ndarray],
    config: KeyframeConfig = KeyframeConfig(mode="rig"),
    *,
    split: bool = False,
):
    """The 'rig' rule's keyframe events before merging (see the module docstring).

    gripper: f32[T, A]; state: f32[T, >= A*7] or None; tactile: f32[T, A, 12] or None.
    Returns bool[T] (False at frame 0, True at the last frame), or with ``split`` a dict of
    bool[T] per cause: 'gripper', 'rest', 'contact', 'shear', 'last'.
    """
    gripper = np.asarray(gripper, np.float64)
    if gripper.ndim == 1:
        gripper = gripper[:, None]
    t, arms = gripper.shape
    events = {k: np.zeros(t, bool) for k in ("gripper", "rest", "contact", "shear", "last")}
    events["last"][t - 1] = True

    changing = np.zeros(t, bool)
    changing[1:] = np.any(np.abs(np.diff(gripper, axis=0)) > config.gripper_delta, axis=1)
    events["gripper"][1:] = changing[1:] & ~changing[:-1]  # a change starts
    events["gripper"][2:] |= ~changing[2:] & changing[1:-1] & changing[:-2]  # a ramp (>= 2 frames) has ended

    if state is not None:
        state = np.asarray(state, np.float64)
        if state.ndim != 2 or state.shape[0] != t or state.shape[1] < arms * 7:
            raise ValueError(f"state must be f32[T={t}, >= {arms * 7}], got shape {state.shape}")
        per_arm = state[:, : arms * 7].reshape(t, arms, 7)
        step = np.zeros((t, arms))
        turn = np.zeros((t, arms))
        step[1:] = np.linalg.norm(np.diff(per_arm[..., 0:3], axis=0), axis=-1)
        turn[1:] = np.abs(wrap_angle(np.diff(per_arm[..., 3:6], axis=0))).max(axis=-1)
        at_rest = (step < config.rest_speed) & (turn < config.rest_rot_speed)
        # motion in units of the 'moving' thresholds: > 1 is moving
        motion = np.maximum(step / max(config.move_speed, 1e-12), turn / max(config.move_rot_speed, 1e-12))
        for a in range(arms):
            was_moving = False
            for i in range(1, t):
                slowed = config.slowdown is not None and motion[i, a] < config.slowdown * motion[i - 1, a]
                if was_moving and (at_rest[i, a] or (slowed and motion[i - 1, a] > 1)):
                    events["rest"][i] = True
                    was_moving = False
                elif motion[i, a] > 1:
                    was_moving = True

    if tactile is not None:
        tactile = np.asarray(tactile, np.float64)
        if tactile.ndim != 3 or tactile.shape[:2] != (t, arms) or tactile.shape[2] < 12:
            raise ValueError(f"tactile must be f32[T={t}, A={arms}, 12], got shape {tactile.shape}")
        for name, cols, threshold in (("contact", (0, 6), config.contact_force), ("shear", (1, 7), config.shear_force)):
            if threshold is None:
                continue
            force = tactile[:, :, list(cols)].max(axis=-1)  # f32[T, A]
            above = force >= threshold
            below = force < config.contact_release * threshold
            n = config.contact_frames
            for a in range(arms):
                on = bool(above[0, a])
                for i in range(1, t):
                    if not on and above[i : i + n, a].all():
                        on, events[name][i] = True, True
                    elif on and below[i : i + n, a].all():
                        on, events[name][i] = False, True
    if split:
        return events
    return np.any(np.stack(list(events.values())), axis=0)


def event_frames(phase: np.ndarray) -> np.ndarray:
    """Frames where a per-frame label changes (e.g. a scripted expert's phase): i64[K] of i > 0
    with ``phase[i] != phase[i - 1]``."""
    phase = np.asarray(phase)
    return np.flatnonzero(phase[1:] != phase[:-1]).astype(np.int64) + 1


def match_events(found: np.ndarray, reference: np.ndarray, tolerance: int = 2) -> dict:
    """How well keyframes match reference event frames, one to one within +-``tolerance`` frames.

    Greedy in order of distance (each found frame and each reference frame used at most once).
    Returns ``{'matched', 'found', 'reference', 'precision', 'recall'}`` (precision and recall
    are 1.0 when their denominator is zero).
    """
    found, reference = np.asarray(found, np.int64), np.asarray(reference, np.int64)
    pairs = sorted((abs(int(f) - int(r)), i, j) for i, f in enumerate(found) for j, r in enumerate(reference)
                   if abs(int(f) - int(r)) <= tolerance)
    used_f, used_r = set(), set()
    for _, i, j in pairs:
        if i not in used_f and j not in used_r:
            used_f.add(i)
            used_r.add(j)
    m = len(used_f)
    return {"matched": m, "found": len(found), "reference": len(reference),
            "precision": m / len(found) if len(found) else 1.0,
            "recall": m / len(reference) if len(reference) else 1.0}


def phase_match_report(episodes, config: KeyframeConfig, tolerance: int = 2) -> dict:
    """Keyframes of recorded expert episodes against the frames where the expert's phase changes.

    episodes: dicts with ``state`` f32[T, A*7], ``tactile`` f32[T, A, 12], ``action`` f32[T, A*7]
    (the gripper command is its 7th value per arm, as ``standardize_rig`` reads it), ``joint_vel``
    f32[T, A*7] arm joints, ``phase`` i[T] (``mla_jax.sim.experts.expert_episodes`` makes them).
    Returns pooled ``precision`` / ``recall`` (``match_events`` within +-``tolerance``), the mean
    ``keyframes`` and ``phase_changes`` per episode, and per episode ``(keyframes, phase changes)``.
    """
    matched = found = reference = 0
    per_episode = []
    for ep in episodes:
        state = np.asarray(ep["state"])
        arms = state.shape[1] // 7
        gripper = np.asarray(ep["action"])[:, 6::7][:, :arms]
        kf = discover_keyframes(gripper, ep.get("joint_vel"), config, state=state, tactile=ep.get("tactile"))
        ref = event_frames(ep["phase"])
        m = match_events(kf, ref, tolerance)
        matched, found, reference = matched + m["matched"], found + m["found"], reference + m["reference"]
        per_episode.append((kf.tolist(), ref.tolist()))
    n = max(len(per_episode), 1)
    return {"precision": matched / found if found else 1.0, "recall": matched / reference if reference else 1.0,
            "keyframes": found / n, "phase_changes": reference / n, "episodes": per_episode}


def merge_close_keyframes(keyframes: np.ndarray, min_gap: int) -> np.ndarray:
    """Drops every keyframe followed by another less than ``min_gap`` frames later.

    keyframes: i64[K] increasing. Returns i64[K'] with consecutive gaps >= min_gap.
    """
    kept: list = []
    for k in keyframes.tolist():
        while kept and k - kept[-1] < min_gap:
            kept.pop()
        kept.append(k)
    return np.asarray(kept, np.int64)


def next_keyframe_after(keyframes: np.ndarray, num_frames: int) -> np.ndarray:
    """For every frame t, the index of the first keyframe > t, or -1 past the last one.

    keyframes: i64[K] increasing. Returns i64[T].
    """
    frames = np.arange(num_frames)
    pos = np.searchsorted(keyframes, frames, side="right")
    out = np.full(num_frames, -1, np.int64)
    valid = pos < len(keyframes)
    out[valid] = keyframes[pos[valid]]
    return out
