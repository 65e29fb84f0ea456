"""What each dataset looks like: its keys, its state/action layout, its control rate.

The table covers our rig (``mla_rig_*``, any task), the Bridge V2 copy we read
(``bridge_dataset``, the Octo/OpenVLA ``bridge_orig`` schema), and the other datasets of the
paper's pretraining mixture (its Table of 28 datasets). For most of the latter we hold no sample:
their keys follow the Open X-Embodiment releases as documented by the Octo/OpenVLA
standardization code, ``verified=False`` marks the entries not checked against a real episode
here, and ``None`` means unknown. ``control_hz`` comes from the OXE dataset overview where known.

Layouts (``state_layout`` / ``action_layout``):
* 'eef_pos_euler': per arm xyz (3), Euler rpy (3), gripper (1), i.e. our schema as is.
* 'eef_pos_quat': xyz (3), quaternion (4, ``quat_order``), gripper (1); rpy derived on read.
* 'eef_delta_euler': per arm delta xyz, delta rpy, gripper: our action schema as is.
* 'joint' / 'none': no end-effector state; the pretraining stage marks state absent.

LeRobot datasets (read from a local root with ``meta/info.json``; ``mla_jax.data.lerobot``): the
rig's export keeps its ``mla_rig_<task>`` name and spec; a third-party one is named
``lerobot_<name>`` and described by ``lerobot_spec`` in LeRobot's feature names (an entry in
``_LEROBOT_TABLE``; a ``lerobot_*`` name without one gets the generic layout: main camera
``observation.images.front``, no wrist camera, ``observation.state`` 'eef_pos_euler',
``action`` 'eef_delta_euler').
"""
from __future__ import annotations

import dataclasses
import re
from typing import Optional, Tuple

from mla_jax.errors import UnknownNameError


@dataclasses.dataclass(frozen=True)
class DatasetSpec:
    """Key mapping of one dataset kind onto ``mla_jax.types``.

    kind: which standardize function reads it ('mla_rig', 'bridge', 'oxe').
    image_key / wrist_image_key / depth_key: keys under ``steps/observation`` (None: absent).
    state_keys: observation keys concatenated into the state vector (None entries: unknown).
    action_keys: keys under ``steps/action`` concatenated in order (() : ``action`` is a tensor).
    language_key: the step-level instruction key ('observation/...' when it is an observation key).
    default_action_source: 'keyframe' for keyframe datasets, 'recorded' for dense teleop data.
    default_keyframe_mode: the keyframe rule used when ``KeyframeConfig.mode`` is None: 'rig' for
      our rig (its joint velocities never look stopped; see ``mla_jax.data.keyframes``),
      'peract' for the rest.
    default_action_bounds: the action normalization rule when ``DataConfig.action_bounds`` is '':
      'quantile' ([q01, q99], the paper's: real teleoperation has outliers) or 'minmax' (the rig's
      scripted experts have none; their largest commands, full-speed moves and the turn to an
      object's heading, are the 1% tails that q01/q99 would clip).
    """

    name: str
    kind: str
    image_key: Optional[str]
    wrist_image_key: Optional[str] = None
    depth_key: Optional[str] = None
    state_keys: Tuple[Optional[str], ...] = ("state",)
    state_layout: str = "eef_pos_euler"
    action_keys: Tuple[str, ...] = ()
    action_layout: str = "eef_delta_euler"
    language_key: str = "language_instruction"
    quat_order: str = "xyzw"
    control_hz: Optional[float] = None
    num_arms: int = 1
    default_action_source: str = "recorded"
    default_keyframe_mode: str = "peract"
    default_action_bounds: str = "quantile"
    verified: bool = False
    notes: str = ""


RIG_SPEC = DatasetSpec(
    name="mla_rig",
    kind="mla_rig",
    image_key="image",
    wrist_image_key="wrist_image",
    depth_key="depth",
    state_keys=("state",),
    default_action_source="keyframe",
    default_keyframe_mode="rig",
    default_action_bounds="minmax",
    verified=True,
    notes="Our MJX rig; schema in mla_jax.sim.rlds_writer. num_arms read from episode_metadata.",
)

_OXE = "oxe"


def _oxe(name, image, wrist=None, depth=None, state=(None,), state_layout="none", action_keys=(),
         action_layout="eef_delta_euler", language="language_instruction", hz=None, notes="", **kw):
    return DatasetSpec(name=name, kind=_OXE, image_key=image, wrist_image_key=wrist, depth_key=depth,
                       state_keys=tuple(state), state_layout=state_layout, action_keys=tuple(action_keys),
                       action_layout=action_layout, language_key=language, control_hz=hz, notes=notes, **kw)


_NLI = "observation/natural_language_instruction"

_TABLE = (
    DatasetSpec(
        name="bridge_dataset", kind="bridge", image_key="image_0", wrist_image_key=None,
        state_keys=("state",), state_layout="eef_pos_euler", control_hz=5.0, verified=True,
        notes="Bridge V2 (Octo/OpenVLA copy): state = EEF xyz, rpy, gripper; action = EEF delta "
              "xyz, delta rpy, gripper (1 open, 0 closed); image_1..3 are other cameras (may be empty).",
    ),
    _oxe("bridge", "image", state=("state",), state_layout="eef_pos_euler",
         action_keys=("world_vector", "rotation_delta", "open_gripper"), language=_NLI, hz=5.0,
         notes="The official OXE copy of Bridge; open_gripper is a bool."),
    _oxe("kuka", "image", state=("clip_function_input/base_pose_tool_reached", "gripper_closed"),
         state_layout="eef_pos_quat", action_keys=("world_vector", "rotation_delta", "gripper_closedness_action"),
         language=_NLI, hz=10.0, notes="Tensors zlib-encoded; gripper is 'closedness' (invert)."),
    _oxe("fractal20220817_data", "image", state=("base_pose_tool_reached", "gripper_closed"),
         state_layout="eef_pos_quat", action_keys=("world_vector", "rotation_delta", "gripper_closedness_action"),
         language=_NLI, hz=3.0, notes="RT-1; gripper closedness in [-1, 1] (invert and rescale)."),
    _oxe("robo_net", "image", state=("state",), state_layout="none", hz=1.0,
         notes="Several robots; state layout differs per robot."),
    _oxe("language_table", "rgb", state=("effector_translation",), state_layout="none",
         action_layout="planar_delta_xy", language="observation/instruction", hz=10.0,
         notes="2-D end-effector translation actions; instruction stored as int32 UTF-8 codes."),
    _oxe("bc_z", "image", state=("present/xyz", "present/axis_angle", "present/sensed_close"),
         state_layout="none", action_keys=("future/xyz_residual", "future/axis_angle_residual",
                                           "future/target_close"),
         language=_NLI, hz=10.0, notes="Axis-angle rotations; actions are 10-step futures (take the first)."),
    _oxe("maniskill_dataset_converted_externally_to_rlds", "image", wrist="wrist_image", depth="depth",
         state=("tcp_pose", "gripper_state"), state_layout="eef_pos_quat", quat_order="wxyz", hz=20.0,
         notes="Simulated Panda; depth available."),
    _oxe("droid", "exterior_image_1_left", wrist="wrist_image_left",
         state=("cartesian_position", "gripper_position"), state_layout="eef_pos_euler",
         action_keys=(), hz=15.0, notes="Action is absolute joint velocity/cartesian; use action_dict/cartesian_velocity."),
    _oxe("roboset", None, notes="RoboSet (RoboHive); not in the OXE TFDS catalogue under this name; keys unknown."),
    _oxe("fmb", "image_side_1", wrist="image_wrist_1", depth="image_side_1_depth",
         state=("eef_pose", "state_gripper_pose"), state_layout="eef_pos_quat", hz=10.0,
         notes="Functional Manipulation Benchmark; depth available."),
    _oxe("taco_play", "rgb_static", wrist="rgb_gripper", depth="depth_static",
         state=("robot_obs",), state_layout="none", action_keys=("rel_actions_world",), hz=15.0,
         notes="robot_obs[:7] is EEF xyz, rpy, gripper width."),
    _oxe("roboturk", "front_rgb", hz=10.0, notes="No proprioception."),
    _oxe("berkeley_autolab_ur5", "image", wrist="hand_image", depth="depth", state=("robot_state",),
         state_layout="none", action_keys=("world_vector", "rotation_delta", "gripper_closedness_action"),
         language=_NLI, hz=5.0),
    _oxe("nyu_franka_play_dataset_converted_externally_to_rlds", "image", depth="depth",
         state=("state",), state_layout="none", hz=3.0),
    _oxe("stanford_hydra_dataset_converted_externally_to_rlds", "image", wrist="wrist_image",
         state=("state",), state_layout="none", hz=10.0, notes="state[:7] EEF xyz + rpy (verify), then joints."),
    _oxe("jaco_play", "image", wrist="image_wrist", state=("end_effector_cartesian_pos",),
         state_layout="none", action_keys=("world_vector", "gripper_closedness_action"), language=_NLI, hz=10.0),
    _oxe("dobbe", "wrist_image", state=("xyz", "rot", "gripper"), state_layout="none", hz=3.75,
         notes="Hand-held Stick; the only camera is the wrist."),
    _oxe("toto", "image", state=("state",), state_layout="joint", language=_NLI, hz=30.0),
    _oxe("austin_sirius_dataset_converted_externally_to_rlds", "image", wrist="wrist_image",
         state=("state",), state_layout="none", hz=20.0),
    _oxe("robomind", None, notes="RoboMIND; not an OXE release; keys unknown."),
    _oxe("furniture_bench_dataset_converted_externally_to_rlds", "image", wrist="wrist_image",
         state=("state",), state_layout="none", hz=10.0, notes="state[:7] EEF xyz + quaternion."),
    _oxe("austin_sailor_dataset_converted_externally_to_rlds", "image", wrist="wrist_image",
         state=("state",), state_layout="none", hz=20.0),
    _oxe("utokyo_pr2_tabletop_manipulation_converted_externally_to_rlds", "image",
         state=("state",), state_layout="none", hz=10.0),
    _oxe("utokyo_xarm_pick_and_place_converted_externally_to_rlds", "image", wrist="hand_image",
         state=("end_effector_pose",), state_layout="none", hz=10.0),
    _oxe("cmu_stretch", "image", state=("state",), state_layout="none", hz=10.0),
    _oxe("dlr_sara_grid_clamp_converted_externally_to_rlds", "image", state=("state",), state_layout="none"),
    _oxe("austin_buds_dataset_converted_externally_to_rlds", "image", wrist="wrist_image",
         state=("state",), state_layout="joint", hz=20.0),
    _oxe("utokyo_pr2_opening_fridge_converted_externally_to_rlds", "image",
         state=("state",), state_layout="none", hz=10.0),
)

LEROBOT_PREFIX = "lerobot_"
_OBS = "observation."


def lerobot_spec(name: str, *, image: str = "observation.images.front", wrist: Optional[str] = None,
                 state: Optional[str] = "observation.state", state_layout: str = "eef_pos_euler",
                 action: str = "action", action_layout: str = "eef_delta_euler", quat_order: str = "xyzw",
                 hz: Optional[float] = None, notes: str = "", **kw) -> DatasetSpec:
    """The spec of a third-party LeRobot dataset, from its LeRobot feature names.

    image / wrist: camera features ('observation.images.<cam>', video or embedded image); state:
    the state vector feature (None: no state) in ``state_layout``; action: 'action' (or
    'action.<part>') in ``action_layout``. The task text of each frame (LeRobot's ``task``) is
    the language instruction. The reader maps feature 'observation.<k>' to step key
    'observation/<k>' (``lerobot_format.feature_name``), so the spec reads as an OXE one
    (kind 'oxe': one arm, 7-D EEF delta actions; wrist views are not read, as for OXE).
    """
    def obs(feature: Optional[str], what: str) -> Optional[str]:
        if feature is None:
            return None
        if not feature.startswith(_OBS):
            raise ValueError(f"lerobot_spec {name!r}: {what} feature {feature!r} must start with {_OBS!r}")
        return feature[len(_OBS):]

    if action != "action" and not action.startswith("action."):
        raise ValueError(f"lerobot_spec {name!r}: action feature {action!r} must be 'action' or 'action.<part>'")
    return DatasetSpec(
        name=name, kind=_OXE, image_key=obs(image, "image"), wrist_image_key=obs(wrist, "wrist"),
        state_keys=(obs(state, "state"),), state_layout=state_layout if state else "none",
        action_keys=() if action == "action" else (action[len("action."):],), action_layout=action_layout,
        language_key="language_instruction", quat_order=quat_order, control_hz=hz,
        notes=notes or "LeRobot dataset (mla_jax.data.lerobot).", **kw)


# Third-party LeRobot datasets whose features differ from lerobot_spec's defaults, e.g.
#   lerobot_spec("lerobot_my_arm", image="observation.images.top", wrist="observation.images.wrist", hz=30.0),
_LEROBOT_TABLE: Tuple[DatasetSpec, ...] = ()

REGISTRY = {spec.name: spec for spec in _TABLE + _LEROBOT_TABLE}

_RIG_NAME = re.compile(r"^mla_rig_[a-z0-9_]+$")
_LEROBOT_NAME = re.compile(rf"^{LEROBOT_PREFIX}[a-z0-9_]+$")


def get_spec(name: str) -> DatasetSpec:
    """The spec of a dataset name; ``mla_rig_<task>`` names all map to the rig spec, a
    ``lerobot_<name>`` without a table entry to ``lerobot_spec``'s generic layout."""
    if _RIG_NAME.match(name):
        return dataclasses.replace(RIG_SPEC, name=name)
    if name not in REGISTRY and _LEROBOT_NAME.match(name):  # hook: generic LeRobot layout
        return lerobot_spec(name)
    try:
        return REGISTRY[name]
    except KeyError:
        raise UnknownNameError(
            f"unknown dataset {name!r}: not 'mla_rig_<task>', not 'lerobot_<name>' and not in mla_jax.data.registry "
            f"(known: {sorted(REGISTRY)})"
        ) from None
