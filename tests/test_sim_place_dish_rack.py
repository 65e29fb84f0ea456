"""``place_dish_rack``: initial conditions, contact pairs, the success predicate on set poses,
progress stages, and (slow) the scripted expert's success rate."""
import mla_jax  # noqa: F401
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from mujoco.mjx._src import collision_driver

from mla_jax.sim import env as env_lib
from mla_jax.sim.experts import make_expert_rollout
from mla_jax.sim.experts.place_dish_rack import make_expert
from mla_jax.sim.task_api import Task
from mla_jax.sim.tasks import _common, place_dish_rack as pdr


@pytest.fixture(scope="module")
def env():
    return env_lib.make_env(pdr.PlaceDishRack())


def _yaw(q):
    return 2 * np.arctan2(q[..., 3], q[..., 0])


def test_task_protocol_and_constants():
    task = pdr.PlaceDishRack()
    assert isinstance(task, Task)
    assert task.name == "place_dish_rack" and task.num_arms == 1 and "rack" in task.instruction
    assert task.episode_length <= 150
    # The slot leaves play on both sides of the board but less than its thickness.
    play = pdr.SLOT_GAP - 2 * pdr.PLATE_HALF[2]
    assert 0.004 <= play <= 0.012
    # A board leaning in the slot (bottom edge against one wall, face on the other wall's top
    # edge) stays well within the upright tolerance.
    lean = np.arctan2(play, pdr.WALL_TOP - pdr.BASE_TOP)
    assert lean < pdr.UPRIGHT_TOL / 1.5
    # The rim fits the open gripper, with a centimetre to spare.
    assert 2 * pdr.RIM_HALF[0] < 0.08 - 0.02


def test_initial_conditions_random_deterministic_and_in_bounds(env):
    task, model, scene = env.task, env.mj_model, env.scene
    inits = [task.init(jax.random.PRNGKey(k), model, scene) for k in range(16)]
    ids = task.ids
    pa, ra = ids["plate_adr"], ids["rack_adr"]
    plates = np.stack([np.asarray(i.qpos[pa : pa + 7]) for i in inits])
    racks = np.stack([np.asarray(i.qpos[ra : ra + 3]) for i in inits])
    # Opposite sides of the centre line, both sides occur, within the sampling boxes.
    assert np.all(np.sign(plates[:, 1]) == -np.sign(racks[:, 1]))
    assert set(np.sign(plates[:, 1])) == {-1.0, 1.0}
    assert np.all((plates[:, 0] >= pdr.PLATE_X[0]) & (plates[:, 0] <= pdr.PLATE_X[1]))
    assert np.all((np.abs(plates[:, 1]) >= pdr.PLATE_Y[0]) & (np.abs(plates[:, 1]) <= pdr.PLATE_Y[1]))
    assert np.all((racks[:, 0] >= pdr.RACK_X[0]) & (racks[:, 0] <= pdr.RACK_X[1]))
    assert np.all((np.abs(racks[:, 1]) >= pdr.RACK_Y[0]) & (np.abs(racks[:, 1]) <= pdr.RACK_Y[1]))
    np.testing.assert_allclose(plates[:, 2], pdr.PLATE_HALF[2])  # lying flat on the table
    np.testing.assert_allclose(np.linalg.norm(plates[:, 3:], axis=1), 1.0, atol=1e-6)
    assert np.all(np.abs(_yaw(plates[:, 3:])) <= pdr.MAX_YAW + 1e-6)
    assert np.all(np.abs(racks[:, 2]) <= pdr.MAX_YAW + 1e-6)
    assert np.std(plates[:, 0]) > 0.01 and np.std(racks[:, 0]) > 0.01 and np.std(racks[:, 2]) > 0.1
    again = task.init(jax.random.PRNGKey(5), model, scene)
    np.testing.assert_array_equal(np.asarray(again.qpos), np.asarray(inits[5].qpos))
    assert not np.array_equal(np.asarray(inits[5].qpos), np.asarray(inits[6].qpos))
    assert set(inits[0].info) == {
        "bottom_force", "max_bottom_force", "grip_force", "lifted", "upright", "inserted", "touched", "placed"
    }
    arm_adr = list(scene.arms[0].joint_qpos_adr)
    np.testing.assert_allclose(np.asarray(inits[0].qpos)[arm_adr], np.asarray(scene.home_qpos)[arm_adr])
    # The rack's slide/hinge joints put it where qpos says (world x, y, yaw).
    d = mujoco.MjData(model)
    d.qpos[:] = np.asarray(inits[2].qpos)
    mujoco.mj_kinematics(model, d)
    np.testing.assert_allclose(d.xpos[ids["rack"]][:2], racks[2, :2], atol=1e-6)
    mat = d.xmat[ids["rack"]].reshape(3, 3)
    assert np.arctan2(mat[1, 0], mat[0, 0]) == pytest.approx(racks[2, 2], abs=1e-6)


def test_contact_pairs_are_few_and_the_rack_only_meets_the_board(env):
    m = env.mj_model
    names = {tuple(sorted((m.geom(a).name, m.geom(b).name))) for a, b, _ in collision_driver.geom_pairs(m)}
    rack = {"rack_base", "rack_wall_a", "rack_wall_b"}
    rim = {"plate_rim", "plate_rim_cap", "plate_rim_stop_a", "plate_rim_stop_b"}
    hand = {"arm0_left_pad", "arm0_right_pad", "arm0_hand_collision"}
    # board: table, 2 pads, hand, 3 rack geoms; each of the 4 rim geoms: 2 pads, hand.
    assert len(names) == 7 + 4 * 3
    for a, b in names:
        if a in rack or b in rack:
            assert {a, b} - rack == {"plate_board"}
        if a in rim or b in rim:
            assert len({a, b} & rim) == 1 and ({a, b} - rim) <= hand


def _upright_quat(yaw):
    """The board standing on an edge (its normal horizontal), long axis along heading ``yaw``."""
    rot = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float)  # a quarter turn about x
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ rot
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, rot.ravel())
    return q


@pytest.fixture(scope="module")
def settle_and_judge(env):
    """``(case) -> info`` after placing the board by hand and letting it settle (MuJoCo C),
    judged by the task on MJX data with a given tactile reading."""
    task, model = env.task, env.mj_model
    init = task.init(jax.random.PRNGKey(3), model, env.scene)
    mx = env.mjx_model
    judge = jax.jit(lambda info, d, tac: task.update_info(info, mjx.forward(mx, d), tac))

    def run(plate_pos_fn, quat_fn, settle_steps=800, grip=0.0, plate_vel=None):
        d = mujoco.MjData(model)
        d.qpos[:] = np.asarray(init.qpos)
        arm = env.scene.arms[0]
        d.ctrl[list(arm.arm_actuator_ids)] = d.qpos[list(arm.joint_qpos_adr[:7])]
        d.ctrl[arm.gripper_actuator_id] = 0.04
        mujoco.mj_kinematics(model, d)
        rack_pos = d.xpos[task.ids["rack"]].copy()
        rmat = d.xmat[task.ids["rack"]].reshape(3, 3)
        rack_yaw = np.arctan2(rmat[1, 0], rmat[0, 0])
        a = task.ids["plate_adr"]
        d.qpos[a : a + 3] = plate_pos_fn(rack_pos, rmat)
        d.qpos[a + 3 : a + 7] = quat_fn(rack_yaw)
        for _ in range(settle_steps):
            mujoco.mj_step(model, d)
        if plate_vel is not None:
            v = task.ids["plate_dof"]
            d.qvel[v : v + 3] = plate_vel
        tac = jnp.zeros((1, 12)).at[0, 0].set(grip).at[0, 6].set(grip)
        info = judge(init.info, mjx.put_data(model, d), tac)
        return {k: np.asarray(v) for k, v in info.items()}, d

    return run


def _in_slot(rack_pos, rmat, along=0.0, lateral=0.0, lift=0.0005):
    return rack_pos + rmat @ np.array([along, lateral, pdr.BASE_TOP + pdr.PLATE_HALF[1] + lift])


def test_success_when_standing_released_in_the_slot(env, settle_and_judge):
    info, d = settle_and_judge(_in_slot, _upright_quat)
    task = env.task
    assert info["placed"] and info["inserted"] and info["touched"]
    # The board rests on the slot bottom with about its weight (65 g; how the load splits
    # between the bottom and the walls it leans on is up to the solver): the force event the
    # expert feels, well past the touch threshold.
    weight = (pdr.PLATE_MASS + pdr.RIM_MASS) * 9.81
    assert 0.7 * weight < info["bottom_force"] < 1.6 * weight
    assert info["bottom_force"] > 1.5 * pdr.TOUCH_FORCE
    # Released upright, the board tips (the rim sits on one face) until it leans on a wall top,
    # at the angle the slot's play allows, well inside the upright tolerance.
    normal = d.xmat[task.ids["plate"]].reshape(3, 3)[:, 2]
    lean = np.arctan2(pdr.SLOT_GAP - 2 * pdr.PLATE_HALF[2], pdr.WALL_TOP - pdr.BASE_TOP)
    assert abs(normal[2]) == pytest.approx(np.sin(lean), abs=0.02)
    assert abs(normal[2]) < np.sin(pdr.UPRIGHT_TOL)
    # The damped rack did not move under the board.
    rack_q = d.qpos[task.ids["rack_adr"] : task.ids["rack_adr"] + 3]
    init = task.init(jax.random.PRNGKey(3), env.mj_model, env.scene)
    np.testing.assert_allclose(rack_q, np.asarray(init.qpos)[task.ids["rack_adr"] : task.ids["rack_adr"] + 3], atol=1e-4)
    assert bool(task.success(info, mjx.put_data(env.mj_model, d)))


def test_no_success_off_the_slot_lying_flat_held_or_moving(env, settle_and_judge):
    task = env.task
    # Lying flat on the table, beside the rack.
    flat = lambda rack_pos, rmat: rack_pos + rmat @ np.array([0.0, 0.12, pdr.PLATE_HALF[2]])
    info, d = settle_and_judge(flat, lambda yaw: np.asarray(_common.yaw_quat(yaw)))
    assert not info["placed"] and not info["inserted"] and not bool(task.success(info, mjx.put_data(env.mj_model, d)))
    # Placed earlier but knocked out of the slot since: no success.
    assert not bool(task.success(dict(info, placed=jnp.asarray(True)), mjx.put_data(env.mj_model, d)))
    # Upright and still in the slot, but the pads still pinch it.
    info, _ = settle_and_judge(_in_slot, _upright_quat, grip=3.0)
    assert info["inserted"] and not info["placed"] and info["grip_force"] == pytest.approx(3.0)
    # Upright in the slot's footprint but held 3 cm above its bottom (judged before it falls).
    high = lambda rack_pos, rmat: _in_slot(rack_pos, rmat, lift=0.03)
    info, _ = settle_and_judge(high, _upright_quat, settle_steps=0)
    assert info["inserted"] and not info["placed"] and not info["touched"]
    # Upright on the table beside the slot (outside its lateral bounds).
    beside = lambda rack_pos, rmat: rack_pos + rmat @ np.array([0.0, 0.06, pdr.PLATE_HALF[1]])
    info, _ = settle_and_judge(beside, _upright_quat, settle_steps=0)
    assert not info["inserted"] and not info["placed"]
    # In the slot but still moving fast.
    info, _ = settle_and_judge(_in_slot, _upright_quat, plate_vel=(0.0, 0.0, -0.2))
    assert info["inserted"] and not info["placed"]


def test_progress_climbs_through_the_stages_and_success_is_the_last(env, settle_and_judge):
    task = env.task
    _, d = settle_and_judge(_in_slot, _upright_quat)
    standing = mjx.put_data(env.mj_model, d)  # the board standing in the slot
    init = task.init(jax.random.PRNGKey(0), env.mj_model, env.scene)
    info = dict(init.info)
    values = [float(task.progress(info, standing))]
    succ = [bool(task.success(info, standing))]
    for stage in ("lifted", "upright", "inserted", "touched", "placed"):
        info = dict(info, **{stage: jnp.asarray(True)})
        values.append(float(task.progress(info, standing)))
        succ.append(bool(task.success(info, standing)))
    np.testing.assert_allclose(values, [0.0, 0.2, 0.4, 0.6, 0.8, 1.0], atol=1e-6)
    assert succ == [False] * 5 + [True]


def test_events_latch(env):
    """Flags raised once stay raised though their conditions no longer hold (the board lies flat)."""
    task = env.task
    init = task.init(jax.random.PRNGKey(0), env.mj_model, env.scene)
    d = mujoco.MjData(env.mj_model)
    d.qpos[:] = np.asarray(init.qpos)
    mujoco.mj_forward(env.mj_model, d)
    data = mjx.put_data(env.mj_model, d)  # the initial scene: board flat on the table
    raised = {k: (jnp.asarray(True) if v.dtype == bool else v) for k, v in init.info.items()}
    info = task.update_info(raised, data, jnp.zeros((1, 12)))
    assert all(bool(info[k]) for k in ("lifted", "upright", "inserted", "touched", "placed"))
    fresh = task.update_info(init.info, data, jnp.zeros((1, 12)))
    assert not any(bool(fresh[k]) for k in ("lifted", "upright", "inserted", "touched", "placed"))


@pytest.mark.slow
def test_expert_success_rate_over_100_episodes():
    env = env_lib.make_env(pdr.PlaceDishRack())
    expert = make_expert(env)
    run = make_expert_rollout(env, expert, env.task.episode_length, observe=False)
    succ, touched, peak, phase = [], [], [], []
    for start in range(0, 100, 20):
        keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(start, start + 20))
        _, traj = run(keys)
        succ += list(np.asarray(traj.success[:, -1]))
        touched += list(np.asarray(traj.info["touched"][:, -1]))
        peak += list(np.asarray(traj.info["max_bottom_force"][:, -1]))
        phase += list(np.asarray(traj.phase[:, -1]))
    succ, touched, peak, phase = map(np.asarray, (succ, touched, peak, phase))
    rate = float(np.mean(succ))
    print(f"place_dish_rack: expert success {rate:.2%} over {len(succ)} episodes")
    assert rate >= 0.9
    # Successful episodes went through the slot-bottom force event and ended in ``done``.
    assert np.all(touched[succ]) and np.all(peak[succ] > pdr.TOUCH_FORCE)
    assert np.all(phase[succ] == expert.done_phase)
