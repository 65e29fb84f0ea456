"""The MJX rig: primitive scenes, end-effector control, tactile pads, ray-cast cameras, pure env.

Public surface:

* ``scene``: ``build_scene``, ``ObjectSpec``, ``object_xml``, ``GeomSpec``, ``CameraSpec``, ``PhysicsSpec``,
  ``SceneInfo``/``ArmInfo`` (ids), ``OBJECT_CONTACT_ATTRS`` for XML-fragment objects.
* ``control``: actions -> joint targets (``ik_targets``), ``arm_state``, ``tcp_pose``, Euler helpers.
* ``tactile``: ``tactile_readings`` (f32[A, 12]), ``pad_tactile``, ``pad_features``.
* ``camera``: ``render``, ``intrinsics``, ``extrinsics``, ``point_cloud``, ``camera_point_cloud``, ``Workspace``.
* ``task_api``: the ``Task`` protocol, ``TaskInit``, ``FreeTask``.
* ``env``: ``make_env``/``RigEnv`` (``reset``, ``step``, ``observe``), ``SimState``,
  ``RigObservation``, ``make_rollout``/``rollout``.
* ``probes``: ``probe_task(task, 'colour' | 'size' | 'distractor')``, generalization probes.

Submodules are imported explicitly (``from mla_jax.sim.env import make_env``) so that importing
one part does not compile or load the others.
"""
