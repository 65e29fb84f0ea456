"""The dual-arm ``bimanual_lift`` task and its scripted expert: initial conditions, the success
rule, why one arm cannot succeed, and (slow) the expert's success rate and a one-arm attempt."""
import mla_jax  # noqa: F401
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mla_jax.sim import env as env_lib
from mla_jax.sim.experts import make_expert_rollout
from mla_jax.sim.experts.bimanual_lift import make_expert
from mla_jax.sim.scene import FINGER_RANGE
from mla_jax.sim.tasks import _common, bimanual_lift
from mla_jax.sim.tasks.bimanual_lift import BimanualLift

G = 9.81


@pytest.fixture(scope="module")
def lift_env():
    return env_lib.make_env(BimanualLift())


def test_task_attributes(lift_env):
    task = lift_env.task
    assert task.name == "bimanual_lift" and task.num_arms == 2 and task.instruction
    assert lift_env.action_dim == 14 and task.episode_length <= 120


def test_initial_conditions_random_deterministic_and_within_bounds(lift_env):
    task, model, scene = lift_env.task, lift_env.mj_model, lift_env.scene
    adr = _common.free_joint_qpos_adr(model, scene.object_body_ids["box"])
    inits = [task.init(jax.random.PRNGKey(k), model, scene) for k in range(16)]
    pos = np.stack([np.asarray(i.qpos[adr : adr + 3]) for i in inits])
    quats = np.stack([np.asarray(i.qpos[adr + 3 : adr + 7]) for i in inits])
    x0, x1 = bimanual_lift.BOX_X
    y0, y1 = bimanual_lift.BOX_Y
    assert np.all((pos[:, 0] >= x0) & (pos[:, 0] <= x1)) and np.all((pos[:, 1] >= y0) & (pos[:, 1] <= y1))
    np.testing.assert_allclose(pos[:, 2], bimanual_lift.BOX_HALF[2])  # resting on the table
    assert np.std(pos[:, 0]) > 0.01 and np.std(pos[:, 1]) > 0.005
    np.testing.assert_allclose(np.linalg.norm(quats, axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(quats[:, 1:3], 0.0, atol=1e-7)  # heading only: the box lies flat
    yaw = 2 * np.arctan2(quats[:, 3], quats[:, 0])
    assert np.all(np.abs(yaw) <= bimanual_lift.MAX_YAW + 1e-6) and np.std(yaw) > 0.05
    again = task.init(jax.random.PRNGKey(5), model, scene)
    np.testing.assert_array_equal(np.asarray(again.qpos), np.asarray(inits[5].qpos))
    assert not np.array_equal(np.asarray(inits[0].qpos), np.asarray(inits[1].qpos))
    assert set(inits[0].info) == {"grip_force", "held", "height", "tilt", "max_tilt", "max_level_height", "done"}
    assert inits[0].info["grip_force"].shape == (2,) and inits[0].info["held"].shape == (2,)
    # Both arms start at the scene's home posture, gripper open.
    arm_adr = [q for a in scene.arms for q in a.joint_qpos_adr]
    np.testing.assert_allclose(np.asarray(inits[0].qpos)[arm_adr], np.asarray(scene.home_qpos)[arm_adr])


def test_each_arm_reaches_its_handle_top_down(lift_env):
    """For the extreme initial conditions, MuJoCo C IK (damped least squares on the tcp site)
    puts each gripper on its handle pointing down, within the joint limits."""
    model, scene = lift_env.mj_model, lift_env.scene
    body = scene.object_body_ids["box"]
    for x in bimanual_lift.BOX_X:
        for y in bimanual_lift.BOX_Y:
            for yaw in (-bimanual_lift.MAX_YAW, bimanual_lift.MAX_YAW):
                data = mujoco.MjData(model)
                data.qpos[:] = scene.home_qpos
                adr = _common.free_joint_qpos_adr(model, body)
                data.qpos[adr : adr + 3] = (x, y, bimanual_lift.BOX_HALF[2])
                data.qpos[adr + 3 : adr + 7] = (np.cos(yaw / 2), 0, 0, np.sin(yaw / 2))
                mujoco.mj_forward(model, data)
                rot = data.xmat[body].reshape(3, 3)
                for i, arm in enumerate(scene.arms):
                    sign = 1.0 if i == 0 else -1.0  # arm 0 (y = +0.3) takes the handle at local +y
                    target = data.xpos[body] + rot @ np.array([0.0, sign * bimanual_lift.HANDLE_OFFSET, bimanual_lift.GRASP_Z])
                    target_rot = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
                    err = _solve_ik(model, data, arm, target, target_rot)
                    assert err[0] < 2e-3 and err[1] < 0.02, (x, y, yaw, i, err)


def _solve_ik(model, data, arm, target, target_rot, iters=200):
    qadr, dadr = list(arm.joint_qpos_adr[:7]), list(arm.joint_dof_adr[:7])
    lo, hi = np.array(arm.joint_range).T
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    for _ in range(iters):
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        pos, mat = data.site_xpos[arm.tcp_site_id], data.site_xmat[arm.tcp_site_id].reshape(3, 3)
        quat, rv = np.zeros(4), np.zeros(3)
        mujoco.mju_mat2Quat(quat, (target_rot @ mat.T).reshape(-1))
        mujoco.mju_quat2Vel(rv, quat, 1.0)
        e = np.concatenate([target - pos, rv])
        mujoco.mj_jacSite(model, data, jacp, jacr, arm.tcp_site_id)
        jac = np.concatenate([jacp[:, dadr], jacr[:, dadr]])
        dq = jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(6), e)
        data.qpos[qadr] = np.clip(data.qpos[qadr] + 0.5 * dq, lo, hi)
    return np.linalg.norm(e[:3]), np.linalg.norm(e[3:])


def test_one_arm_cannot_hold_the_box_level_by_construction(lift_env):
    """The numbers behind "neither arm can lift it alone", read from the compiled model."""
    model, scene = lift_env.mj_model, lift_env.scene
    body = scene.object_body_ids["box"]
    arm = scene.arms[0]
    # Nothing but the handles fits in the gripper: the box body is wider than its opening both ways.
    box_half = model.geom_size[model.geom("box_body").id]
    assert 2 * min(box_half[:2]) > 2 * FINGER_RANGE
    # The gripper's open hand passes the cap, and its pads close on the stem under the cap.
    stem, cap = model.geom("box_stem0").id, model.geom("box_cap0").id
    pad = model.geom_size[arm.left_pad_geom_id]  # half sizes: width, thickness, height
    assert model.geom_size[cap][0] < FINGER_RANGE - 0.005
    assert model.geom_size[cap][0] - model.geom_size[stem][0] > 2 * pad[1]  # the cap overhangs the pads
    # A one-hand lift by a handle must resist M g L about the pinch axis (the pads' normal);
    # the pads' friction on the stem opposes at most 2 mu N r, the cap resting on the pad tops
    # at most its load (the weight) times a pad's half-width.
    mass = float(model.body_subtreemass[body])
    lever = abs(float(model.geom_pos[stem][1]))
    mu = max(float(model.geom_friction[stem][0]), float(model.geom_friction[arm.left_pad_geom_id][0]))
    kp = float(model.actuator_gainprm[arm.gripper_actuator_id][0])
    force_limit = float(model.actuator_forcerange[arm.gripper_actuator_id][1])
    squeeze = min(force_limit, kp * float(model.geom_size[stem][0]))  # fully-closed command on the stem
    per_pad = squeeze / 2  # the finger equality splits the servo force between the two pads
    r = float(np.hypot(pad[0], pad[2]))  # the pad face's half-diagonal
    moment = mass * G * lever
    capacity = 2 * mu * per_pad * r + mass * G * pad[0]
    assert moment > 5 * capacity, (moment, capacity)
    # With the far end still on the table, the centre can only rise LIFT_HEIGHT by tilting
    # beyond MAX_TILT (the box pivots about its far bottom edge).
    hy, hz = bimanual_lift.BOX_HALF[1], bimanual_lift.BOX_HALF[2]
    tilts = np.linspace(0, np.pi / 2, 10001)
    rise = hy * np.sin(tilts) + hz * np.cos(tilts) - hz
    assert tilts[np.argmax(rise > bimanual_lift.LIFT_HEIGHT)] > bimanual_lift.MAX_TILT + np.deg2rad(10)


def _pose_info(env, pos, tilt_axis, tilt, info=None, grip=(0.0, 0.0)):
    """The task's ``update_info`` with the box placed at ``pos`` tilted by ``tilt`` about ``tilt_axis``
    (kinematics by MuJoCo C, handed to MJX with ``put_data``: the task reads ``xpos``/``xmat``)."""
    task, model, scene = env.task, env.mj_model, env.scene
    init = task.init(jax.random.PRNGKey(0), model, scene)
    data = mujoco.MjData(model)
    data.qpos[:] = np.asarray(init.qpos)
    adr = _common.free_joint_qpos_adr(model, scene.object_body_ids["box"])
    axis = np.asarray(tilt_axis, float) / np.linalg.norm(tilt_axis)
    data.qpos[adr : adr + 3] = pos
    data.qpos[adr + 3 : adr + 7] = np.concatenate([[np.cos(tilt / 2)], np.sin(tilt / 2) * axis])
    mujoco.mj_forward(model, data)
    d = mjx.put_data(model, data)
    tac = jnp.zeros((2, 12)).at[:, 0].set(jnp.asarray(grip)).at[:, 6].set(jnp.asarray(grip))
    return task.update_info(init.info if info is None else info, d, tac), d


def test_success_needs_the_box_high_and_level(lift_env):
    task = lift_env.task
    rest = bimanual_lift.BOX_HALF[2]
    high = rest + bimanual_lift.LIFT_HEIGHT + 0.02
    # On the table: no success, no progress.
    info, d = _pose_info(lift_env, (0.5, 0.0, rest), (1, 0, 0), 0.0)
    assert float(info["height"]) == pytest.approx(0.0, abs=1e-6) and float(info["tilt"]) == pytest.approx(0.0, abs=1e-3)
    assert not bool(task.success(info, d)) and float(task.progress(info, d)) == pytest.approx(0.0, abs=1e-6)
    # High and tilted 25 degrees (about the box's long-axis-crossing x axis, as a one-hand lift tilts it).
    tilted, d = _pose_info(lift_env, (0.5, 0.0, high), (1, 0, 0), np.deg2rad(25.0))
    assert float(tilted["tilt"]) == pytest.approx(np.deg2rad(25.0), abs=1e-3)
    assert not bool(task.success(tilted, d)) and float(task.progress(tilted, d)) == pytest.approx(0.0, abs=1e-6)
    # High but tilted about another axis: still not level.
    tilted_y, d = _pose_info(lift_env, (0.5, 0.0, high), (0, 1, 0), np.deg2rad(20.0))
    assert not bool(task.success(tilted_y, d))
    # Level but raised only half way: partial progress.
    half, d = _pose_info(lift_env, (0.5, 0.0, rest + bimanual_lift.LIFT_HEIGHT / 2), (1, 0, 0), 0.0, grip=(5.0, 5.0))
    assert not bool(task.success(half, d)) and bool(np.all(half["held"]))
    assert float(task.progress(half, d)) == pytest.approx(0.3 + 0.7 * 0.5, abs=1e-3)
    # High and level (a small 8 degree tilt is within the allowance): success, full progress.
    level, d = _pose_info(lift_env, (0.5, 0.0, high), (1, 0, 0), np.deg2rad(8.0))
    assert bool(task.success(level, d)) and float(task.progress(level, d)) == pytest.approx(1.0)
    assert float(level["height"]) == pytest.approx(high - rest, abs=1e-5)
    # Success latches: putting the box back down keeps it; the peak tilt is remembered.
    later, d = _pose_info(lift_env, (0.5, 0.0, rest), (1, 0, 0), 0.0, info=tilted)
    assert not bool(later["done"]) and float(later["max_tilt"]) == pytest.approx(np.deg2rad(25.0), abs=1e-3)
    later, d = _pose_info(lift_env, (0.5, 0.0, rest), (1, 0, 0), 0.0, info=level)
    assert bool(task.success(later, d)) and float(task.progress(later, d)) == pytest.approx(1.0)


def test_held_follows_both_pads_of_each_arm(lift_env):
    f = bimanual_lift.HOLD_FORCE
    info, _ = _pose_info(lift_env, (0.5, 0.0, bimanual_lift.BOX_HALF[2]), (1, 0, 0), 0.0, grip=(f + 1.0, f - 1.0))
    np.testing.assert_array_equal(np.asarray(info["held"]), [True, False])
    np.testing.assert_allclose(np.asarray(info["grip_force"]), [f + 1.0, f - 1.0])


# ------------------------------------------------------------------------------------------
def _keys(start, n):
    return jax.vmap(jax.random.PRNGKey)(jnp.arange(start, start + n))


@pytest.mark.slow
def test_expert_success_rate_over_100_episodes(lift_env):
    env = lift_env
    expert = make_expert(env)
    run = make_expert_rollout(env, expert, env.task.episode_length, observe=False)
    succ = []
    for start in range(0, 100, 20):
        _, traj = run(_keys(start, 20))
        s = np.asarray(traj.success[:, -1])
        succ += list(s)
        # Successful episodes: both hands held a handle, the box ended up high and level.
        assert np.all(np.asarray(traj.info["held"][s, -1]))
        assert np.all(np.asarray(traj.info["height"][s, -1]) > bimanual_lift.LIFT_HEIGHT)
        assert np.all(np.asarray(traj.info["tilt"][s, -1]) < bimanual_lift.MAX_TILT)
        assert np.all(np.asarray(traj.tactile[s, -1][:, :, [0, 6]]) > 1.0)
    rate = float(np.mean(succ))
    print(f"bimanual_lift: expert success {rate:.2%} over {len(succ)} episodes")
    assert rate >= 0.9


@pytest.mark.slow
def test_one_arm_attempt_fails(lift_env):
    """The expert's script with arm 0 only (arm 1 stays at home, open): arm 0 grips its handle
    and lifts, the box pivots about its far end and never rises level."""
    env = lift_env
    expert = make_expert(env, active_arms=(0,))
    run = make_expert_rollout(env, expert, env.task.episode_length, observe=False)
    _, traj = run(_keys(0, 4))
    info = traj.info
    assert not np.any(np.asarray(traj.success))
    held = np.asarray(info["held"][:, -1])
    assert np.all(held[:, 0]) and not np.any(held[:, 1])  # arm 0 did grip; arm 1 never touched
    # Arm 0 went all the way up ...
    assert np.all(np.asarray(traj.phase[:, -1]) == expert.done_phase)
    # ... but the box only pivoted about its far end: it was never LIFT_HEIGHT up while level
    # and ends tilted beyond MAX_TILT, its centre short of LIFT_HEIGHT.
    assert np.all(np.asarray(info["max_level_height"][:, -1]) < 0.75 * bimanual_lift.LIFT_HEIGHT)
    assert np.all(np.asarray(info["tilt"][:, -1]) > bimanual_lift.MAX_TILT)
    assert np.all(np.asarray(info["height"][:, -1]) < bimanual_lift.LIFT_HEIGHT)
    # The hand did carry its end up: the centre rose more than half of LIFT_HEIGHT.
    assert np.all(np.asarray(info["height"][:, -1]) > 0.5 * bimanual_lift.LIFT_HEIGHT)
