"""The rig's environment: scene ids, reset/step/observe under vmap, IK accuracy, determinism."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mla_jax.geometry import unproject_depth
from mla_jax.sim import control
from mla_jax.sim.env import RigObservation, make_env, make_rollout
from mla_jax.sim.scene import GeomSpec, ObjectSpec, build_scene
from mla_jax.sim.task_api import FreeTask, TaskInit

CUBE = ObjectSpec("cube", [GeomSpec("box", (0.02, 0.02, 0.02), mass=0.1, rgba=(0.9, 0.1, 0.1, 1))], pos=(0.5, 0.0, 0.02))


class RandomCubeTask(FreeTask):
    """The cube's x, y drawn from the reset key (to check determinism per key)."""

    def init(self, key, model, scene):
        base = super().init(key, model, scene)
        adr = model.jnt_qposadr[model.body_jntadr[scene.object_body_ids["cube"]]]
        xy = jax.random.uniform(key, (2,), minval=jnp.array([0.4, -0.15]), maxval=jnp.array([0.6, 0.15]))
        return TaskInit(qpos=base.qpos.at[adr : adr + 2].set(xy), qvel=base.qvel, info=base.info)


@pytest.fixture(scope="module")
def env():
    return make_env(RandomCubeTask([CUBE]))


# Actions of the rollout below, per control step (both environments get the same ones).
ACTIONS = jnp.array(
    [
        [0.03, -0.02, 0.02, 0.0, 0.0, 0.1, 1.0],  # up-forward-right and yaw, gripper open
        [0.0, 0.02, -0.04, 0.1, 0.0, 0.0, 0.0],  # down, roll, close the gripper
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],  # hold
    ]
)


def _scripted(state, obs):
    del obs
    return ACTIONS[jnp.minimum(state.step, ACTIONS.shape[0] - 1)]


@pytest.fixture(scope="module")
def rolled(env):
    """One compiled rollout (reset + observe + step under scan(vmap)), run twice on the same keys."""
    run = make_rollout(env, _scripted, num_steps=3)
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    first, second = run(keys), run(keys)
    return first, second


def test_scene_ids_and_collision_filter():
    xml, info = build_scene(2, [CUBE])
    m = mujoco.MjModel.from_xml_string(xml)
    assert info.num_arms == 2 and m.nu == 16 and m.nmat >= 1
    a0, a1 = info.arms
    assert m.geom(a0.left_pad_geom_id).name == "arm0_left_pad"
    assert m.site(a1.right_pad_site_id).name == "arm1_right_pad"
    assert a1.joint_qpos_adr == tuple(range(9, 18))
    assert info.object_geom_ids["cube"] == (m.geom("cube_geom0").id,)
    # Only pad/hand <-> object, object <-> table, object <-> object pairs may collide.
    colliding = [g for g in range(m.ngeom) if m.geom_contype[g] or m.geom_conaffinity[g]]
    names = {m.geom(g).name for g in colliding}
    assert names == {"table", "cube_geom0"} | {
        f"arm{i}_{n}" for i in range(2) for n in ("left_pad", "right_pad", "hand_collision")
    }
    d = mujoco.MjData(m)
    d.qpos[:] = info.home_qpos
    mujoco.mj_forward(m, d)
    # Dual-arm tcps at y = +-0.3, at the home height, pointing down with the world-aligned frame.
    np.testing.assert_allclose(d.site_xpos[a0.tcp_site_id][1:], [0.3, 0.522], atol=2e-3)
    np.testing.assert_allclose(d.site_xpos[a1.tcp_site_id][1], -0.3, atol=1e-6)
    np.testing.assert_allclose(d.site_xmat[a0.tcp_site_id].reshape(3, 3), np.eye(3), atol=1e-4)


def test_scene_rejects_bad_input():
    with pytest.raises(ValueError, match="num_arms"):
        build_scene(3)
    with pytest.raises(ValueError, match="size for a box"):
        GeomSpec("box", (0.1, 0.1))
    with pytest.raises(ValueError, match="type must be"):
        GeomSpec("cylinder", (0.1, 0.1))
    with pytest.raises(ValueError, match="unique"):
        build_scene(1, [CUBE, CUBE])


def test_euler_conventions_match_mujoco():
    rpy = np.array([0.3, -0.4, 1.2])
    quat = np.zeros(4)
    # Extrinsic x-y-z: rotate about world x, then world y, then world z, i.e. q = qz qy qx,
    # composed here from axis quaternions with MuJoCo's quaternion routines.
    q = np.array([1.0, 0, 0, 0])
    for axis, ang in ((0, rpy[0]), (1, rpy[1]), (2, rpy[2])):
        qa = np.zeros(4)
        qa[0] = np.cos(ang / 2)
        qa[1 + axis] = np.sin(ang / 2)
        mujoco.mju_mulQuat(quat, qa, q)  # later rotations multiply on the left (world axes)
        q = quat.copy()
    ref = np.zeros(9)
    mujoco.mju_quat2Mat(ref, q)
    mat = np.asarray(control.euler_xyz_to_mat(jnp.asarray(rpy)))
    np.testing.assert_allclose(mat, ref.reshape(3, 3), atol=1e-6)
    np.testing.assert_allclose(np.asarray(control.mat_to_euler_xyz(jnp.asarray(mat))), rpy, atol=1e-5)
    np.testing.assert_allclose(np.asarray(control.rotation_log(jnp.asarray(mat @ mat.T))), 0.0, atol=1e-6)


def test_rollout_is_deterministic_per_key_and_vmaps(env, rolled):
    (final, traj), (final2, traj2) = rolled
    np.testing.assert_array_equal(np.asarray(final.data.qpos), np.asarray(final2.data.qpos))
    np.testing.assert_array_equal(np.asarray(traj.observation.image), np.asarray(traj2.observation.image))
    adr = env.mj_model.jnt_qposadr[env.mj_model.body_jntadr[env.scene.object_body_ids["cube"]]]
    cube_xy = np.asarray(final.data.qpos[:, adr : adr + 2])
    assert not np.allclose(cube_xy[0], cube_xy[1])  # different keys, different cubes
    assert np.all((cube_xy >= [0.39, -0.16]) & (cube_xy <= [0.61, 0.16]))
    assert np.asarray(final.step).tolist() == [3, 3]
    np.testing.assert_allclose(np.asarray(traj.action), np.broadcast_to(ACTIONS, (2, 3, 7)))


def test_ik_reaches_commanded_deltas(rolled):
    traj = rolled[0][1]
    x = np.asarray(traj.observation.state)  # [B, T, 7]: state before each action
    # Step 0 starts at rest; step 1 starts while the arm still moves from step 0, so its
    # displacement carries a little of that motion: within 3 mm + 10% and 0.02 rad + 10%.
    for t in range(2):
        want = np.broadcast_to(ACTIONS[t], (2, 7))
        np.testing.assert_allclose(x[:, t + 1, :3] - x[:, t, :3], want[:, :3], atol=3e-3, rtol=0.1)
        np.testing.assert_allclose(x[:, t + 1, 3:6] - x[:, t, 3:6], want[:, 3:6], atol=0.02, rtol=0.1)
    assert np.all(x[:, 1, 6] > 0.95) and np.all(x[:, 2, 6] < 0.2)  # gripper open, then closed


def test_observation_fields(env, rolled):
    final, traj = rolled[0]
    obs = traj.observation
    assert isinstance(obs, RigObservation)
    assert obs.image.shape == (2, 3, 64, 64, 3) and obs.image.dtype == jnp.uint8
    assert obs.wrist_image.shape == (2, 3, 64, 64, 3) and int(obs.wrist_image.max()) == 0
    assert obs.depth.shape == (2, 3, 64, 64) and obs.point_cloud.shape == (2, 3, 1024, 3)
    assert obs.tactile.shape == (2, 3, 1, 12) and obs.state.shape == (2, 3, 7)
    assert obs.joint_pos.shape == (2, 3, 9) and obs.joint_vel.shape == (2, 3, 9)
    assert obs.fingertip_pos.shape == (2, 3, 1, 3)
    assert obs.intrinsics.shape == (2, 3, 3, 3) and obs.extrinsics.shape == (2, 3, 4, 4)
    # Home posture at t = 0: tcp frame aligned with the world, at (0.554, 0, 0.522).
    np.testing.assert_allclose(np.asarray(obs.state[:, 0, :3]), [[0.5545, 0.0, 0.5221]] * 2, atol=2e-3)
    np.testing.assert_allclose(np.asarray(obs.state[:, 0, 3:6]), 0.0, atol=2e-3)
    # The fingertip midpoint is the tcp site up to the soft finger coupling (< 2 mm).
    np.testing.assert_allclose(np.asarray(obs.fingertip_pos[:, :, 0]), np.asarray(obs.state[..., :3]), atol=2e-3)
    np.testing.assert_allclose(np.asarray(obs.joint_pos[:, 0, :7]), np.broadcast_to(np.asarray(env.scene.home_qpos[:7]), (2, 7)), atol=1e-5)
    # The cloud keeps what lies above the table inside the workspace box, without the arm's
    # links: at home (gripper 0.5 m up, outside the box) that is the cube alone, cast at 2x2
    # rays per pixel (the cube covers ~18 pixels of this 64 x 64 view).
    nv = np.asarray(obs.num_valid_points)
    assert nv[:, 0].min() >= 40 and nv.max() < 1024
    pc = np.asarray(obs.point_cloud)
    ws = env.workspace
    assert np.all(pc >= np.asarray(ws.low) - 1e-6) and np.all(pc <= np.asarray(ws.high) + 1e-6)
    assert pc[..., 2].min() >= 0.001 - 1e-6  # no table point
    adr = env.mj_model.jnt_qposadr[env.mj_model.body_jntadr[env.scene.object_body_ids["cube"]]]
    for b in range(2):
        cube = np.asarray(final.data.qpos[b, adr : adr + 3])
        # The cube is seen in the depth map (unprojected with the observation's camera) ...
        pts, valid = unproject_depth(obs.depth[b, :1], obs.intrinsics[b, :1], obs.extrinsics[b, :1])
        seen = np.all(np.abs(np.asarray(pts[0]) - cube) < 0.021, -1) & np.asarray(valid[0])
        assert seen.sum() >= 4
        # ... and at reset every cloud point lies on it (the cube has not moved by the last step).
        on_cube = np.all(np.abs(pc[b, 0] - cube) < 0.021, -1)
        assert on_cube.all()
        assert len(np.unique(pc[b, 0].round(5), axis=0)) == nv[b, 0]  # every kept point once, then repeats
    # Its red colour shows up in the image (the table is brown, the arm grey).
    img = np.asarray(obs.image[:, 0]).astype(int)
    assert ((img[..., 0] > 2 * img[..., 1] + 40) & (img[..., 2] < 60)).sum(axis=(1, 2)).min() >= 4
    assert np.all(np.asarray(obs.tactile[:, 0]) == 0.0)  # nothing touches the pads


def test_bad_action_shape_raises(env):
    s = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"action must have shape \(7,\)"):
        jax.eval_shape(env.step, s, jnp.zeros((14,)))


def test_wrist_camera_switch_overrides_the_task():
    with_wrist = make_env(FreeTask(), wrist_camera=True)
    assert [c.name for c in with_wrist.scene.cameras][1:] == ["arm0_wrist"]
    assert with_wrist.mj_model.cam(with_wrist.scene.camera_ids[1]).name == "arm0_wrist"
    assert len(make_env(FreeTask(wrist_camera=True), wrist_camera=False).scene.cameras) == 1
    assert len(make_env(FreeTask(wrist_camera=True)).scene.cameras) == 2  # None: the task's choice


def test_a_task_contact_cap_sizes_mjx_contacts_and_explicit_physics_overrides_it():
    from mujoco import mjx

    from mla_jax.sim.scene import PhysicsSpec

    def contacts(env):  # MJX's fixed contact layout: one row per contact its collision functions may emit
        d = mjx.make_data(env.mjx_model)
        return d._impl.contact.dist.shape[0]  # as mla_jax.sim.tactile reads MJX contacts

    two_cubes = [CUBE, ObjectSpec("cube2", CUBE.geoms, pos=(0.5, 0.1, 0.02))]
    free = contacts(make_env(FreeTask(two_cubes)))
    capped_task = FreeTask(two_cubes)
    capped_task.max_contact_points = 6
    capped = make_env(capped_task)
    assert capped.scene.physics.max_contact_points == 6 and 6 == contacts(capped) < free
    assert contacts(make_env(capped_task, physics=PhysicsSpec())) == free  # an explicit spec wins


def _tcp_at(env, qpos) -> np.ndarray:
    """MuJoCo C forward kinematics: the tcp position of arm 0 at ``qpos``."""
    data = mujoco.MjData(env.mj_model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(env.mj_model, data)
    return data.site_xpos[env.scene.arms[0].tcp_site_id].copy()


def test_ik_reference_measured_or_commanded_pose(env):
    """An action's deltas add to the measured tcp pose ('measured') or to the pose of the servos'
    joint targets ('command'), whose lead on the measured one is capped; MuJoCo C kinematics of
    the joint targets the IK returns is the reference."""
    m, arm = env.mj_model, env.scene.arms[0]
    qadr = list(arm.joint_qpos_adr[:7])
    home = np.asarray(env.scene.home_qpos)
    data = mujoco.MjData(m)
    data.qpos[:] = home
    ik = jax.jit(lambda d, a, ref: control.ik_targets(env.mjx_model, d, env.scene.arms, a, reference=ref),
                 static_argnums=2)
    action = jnp.array([0.004, -0.003, -0.005, 0.0, 0.0, 0.0, 0.5])

    def targets_tcp(joint_offset, ref):
        data.ctrl[list(arm.arm_actuator_ids)] = home[qadr] + joint_offset
        mujoco.mj_forward(m, data)
        arm_t, _ = ik(mjx.put_data(m, data), action, ref)
        q = home.copy()
        q[qadr] = np.asarray(arm_t[0])
        ctrl_q = home.copy()
        ctrl_q[qadr] = home[qadr] + joint_offset
        return _tcp_at(env, q), _tcp_at(env, ctrl_q)

    measured = _tcp_at(env, home)
    small = np.array([0.0, 0.01, 0.0, -0.01, 0.0, 0.0, 0.0])  # the command ~1 cm off the measured pose
    got, commanded = targets_tcp(small, "measured")
    assert 0.005 < np.linalg.norm(commanded - measured) < 0.02
    np.testing.assert_allclose(got, measured + np.asarray(action[:3]), atol=1e-3)
    got, _ = targets_tcp(small, "command")
    np.testing.assert_allclose(got, commanded + np.asarray(action[:3]), atol=1e-3)
    # a command 5+ cm ahead (a blocked arm) is drawn back to MAX_COMMAND_LEAD from the measured pose
    got, commanded = targets_tcp(5 * small, "command")
    lead = commanded - measured
    assert np.linalg.norm(lead) > 0.04
    want = measured + control.MAX_COMMAND_LEAD * lead / np.linalg.norm(lead) + np.asarray(action[:3])
    np.testing.assert_allclose(got, want, atol=1.5e-3)
    with pytest.raises(ValueError, match="reference must be one of"):
        control.ik_targets(env.mjx_model, mjx.put_data(m, data), env.scene.arms, action, reference="target")
