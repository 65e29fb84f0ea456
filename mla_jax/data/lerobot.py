"""LeRobot datasets in and out: read local LeRobot v3.0 / v2.1 datasets with the RLDS pipeline,
write the rig's demonstrations as LeRobot v3.0.

Reading
-------
A dataset directory holding ``meta/info.json`` is a LeRobot dataset root; ``make_dataset`` and
``dataset_statistics`` read it like a TFDS directory (``DatasetConfig(name, path=<root>)``), and
the samples come out as for RLDS (same keyframes, normalization and batches). Versions read:
v3.0 (many episodes per data and video file) and v2.1 / v2.0 (one parquet, and one mp4 per
camera, per episode). Cameras are read from mp4 video (any codec PyAV decodes; an episode's frame
is the file's frame at ``from_timestamp + timestamp``) or from images embedded in the parquet
(dtype 'image': {bytes, path} structs of PNG/JPEG). Splits: ``info.json``'s ``splits`` (episode
ranges; 'train' = all by default), sliced as TFDS splits ('train[:90%]', 'train[10:20]') and
sharded over processes as TFDS ones.

Which features feed our schema is the dataset's registry entry (``mla_jax.data.registry``):

* the rig's own export keeps the rig's name, ``mla_rig_<task>``, and spec (its features below);
* a third-party dataset is named ``lerobot_<name>``. Without a registry entry it gets the generic
  layout: main camera ``observation.images.front``, ``observation.state`` a 7-vector in our
  'eef_pos_euler' layout (xyz, rpy, gripper), ``action`` a 7-vector in 'eef_delta_euler'
  (delta xyz, delta rpy, gripper in [0, 1]), the frame's task text as the instruction. Other
  feature names or layouts: add ``registry.lerobot_spec("lerobot_<name>", image=..., wrist=...,
  state=..., state_layout=..., action=..., action_layout=...)`` to ``registry._LEROBOT_TABLE``.
  Such a spec reads like an OXE one (``standardize_oxe``: one arm; camera, state, actions, the
  depth feature if the spec names one; no point cloud or tactile; wrist views not read).

Errors are ``DataError`` naming the dataset, the episode ('episode_000003') and the file or
feature: a missing file (``meta/info.json``, the episodes or tasks table, a data or video file an
episode names), an unknown ``codebase_version``, episode lengths that disagree between the
episodes table and the data rows, an undecodable video (or one lacking a frame asked for), a
missing feature or column. Files, features and (v3.0) lengths are checked when the dataset is
opened; frames, columns and (v2.x) lengths when an episode is read, inside ``tf.data``, whence
the pipeline re-raises the ``DataError`` as is.

Writing (the rig's demonstrations)
----------------------------------
``python -m mla_jax.sim.make_demos --task T --episodes N --out DIR --format lerobot`` (default
``--format rlds``) writes ``DIR/mla_rig_<task>/lerobot`` (next to the RLDS ``.../1.0.0``) with
``write_lerobot_dataset``, which takes the same episode dicts as
``mla_jax.sim.rlds_writer.write_rlds_dataset``. Train on it with
``DatasetConfig('mla_rig_<task>', 'DIR/mla_rig_<task>/lerobot')``. Layout (LeRobot v3.0, ``A``
arms, ``H x W`` camera, ``N`` points, ``O`` objects):

* ``videos/observation.images.main/chunk-000/file-000.mp4``: the main camera;
  ``observation.images.wrist`` too when the wrist camera was recorded (``--wrist-camera``).
  Encoding: ``VideoOptions`` (default H.264 4:4:4 at crf 0, decoded within about 2/255 of the
  rendered frames; ``pix_fmt='yuv420p'`` and a higher crf for browser-playable files).
* ``data/chunk-000/file-000.parquet``, one row per frame: ``observation.state`` f32[A*7],
  ``observation.depth`` f32[H, W], ``observation.point_cloud`` f32[N, 3], ``observation.tactile``
  f32[A, 12], ``observation.joint_pos`` / ``observation.joint_vel`` f32[A*9],
  ``observation.fingertip_pos`` f32[A, 3], ``observation.intrinsics`` f32[3, 3],
  ``observation.extrinsics`` f32[4, 4], ``observation.object_pose`` f32[O*7] (when O > 0),
  ``action`` f32[A*7], ``next.reward`` f32, ``next.done`` bool, and LeRobot's ``timestamp``,
  ``frame_index``, ``episode_index``, ``index``, ``task_index``. Arrays are float32 lists
  (multi-dimensional ones nested, as LeRobot stores its Array2D/3D features); their shapes are
  in ``meta/info.json``'s ``features``.
* ``meta/info.json`` (fps = 1 / control_dt), ``meta/stats.json`` (min, max, mean, std, count),
  ``meta/tasks.parquet`` (the task text is the language instruction),
  ``meta/episodes/chunk-000/file-000.parquet`` (LeRobot's columns plus ``episode_metadata/task``,
  ``/seed``, ``/success``, ``/num_arms``: the RLDS episode metadata), ``meta/mla_rig.json``
  (what the RLDS dataset keeps in ``metadata.json``: layout, counts, the run's settings).

Files roll over at LeRobot's sizes (100 MB of data, 200 MB of video per file). The dataset is
written into a hidden temporary directory and renamed into place at the end.

Modules: ``lerobot_format`` (paths, ``info.json``, feature names), ``lerobot_meta`` (the
tables: episodes, tasks, splits), ``lerobot_reader`` (``LeRobotDataset``: frames, ``tf.data``),
``lerobot_writer`` (``write_lerobot_dataset``), ``lerobot_video`` (PyAV encode / decode).
"""
from mla_jax.data.lerobot_format import (CODEBASE_VERSIONS, RIG_CAMERAS, LeRobotInfo, feature_name,  # noqa: F401
                                         is_lerobot_dir, load_info)
from mla_jax.data.lerobot_meta import EpisodeRef, LeRobotMeta, episode_id  # noqa: F401
from mla_jax.data.lerobot_reader import LeRobotDataset, fingerprint  # noqa: F401
from mla_jax.data.lerobot_video import VideoOptions  # noqa: F401
from mla_jax.data.lerobot_writer import write_lerobot_dataset  # noqa: F401

__all__ = ["CODEBASE_VERSIONS", "EpisodeRef", "LeRobotDataset", "LeRobotInfo", "LeRobotMeta", "RIG_CAMERAS",
           "VideoOptions", "episode_id", "feature_name", "fingerprint", "is_lerobot_dir", "load_info",
           "write_lerobot_dataset"]
