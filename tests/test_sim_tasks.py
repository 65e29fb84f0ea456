"""The rig's tasks and scripted experts: registry, initial conditions, event forces, expert success."""
import mla_jax  # noqa: F401
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mla_jax.sim import env as env_lib, experts
from mla_jax.sim.task_api import Task
from mla_jax.sim.tasks import TASK_NAMES, _common, get_task, lift_fragile, press_stamp

# Expert rollouts use the batch size and horizon of tests/test_make_demos.py, so both files
# share one compiled program (through the persistent compile cache).
BATCH = 2


def test_registry_lists_names_and_rejects_unknown():
    assert "press_stamp" in TASK_NAMES
    for name in TASK_NAMES:
        task = get_task(name)
        assert isinstance(task, Task), name
        assert task.name == name and task.num_arms in (1, 2) and task.instruction
    with pytest.raises(KeyError, match="unknown task 'nope'; valid names: press_stamp"):
        get_task("nope")


def test_every_task_has_an_expert():
    assert set(TASK_NAMES) <= set(experts.EXPERT_MODULES)


def test_contact_normal_force_matches_mujoco_c():
    """A 0.3 kg box resting on a fixed plate: MJX's decoded normal force equals C's mj_contactForce and m g."""
    xml = """<mujoco><option cone="pyramidal" timestep="0.002"/>
      <asset><material name="m"/></asset>
      <worldbody>
        <body name="plate"><geom name="plate" type="box" size="0.2 0.2 0.01"/></body>
        <body name="box" pos="0.02 0 0.04"><freejoint/><geom name="box" type="box" size="0.03 0.03 0.03" mass="0.3"/></body>
        <body name="ball" pos="0.5 0 0.5"><freejoint/><geom name="ball" type="sphere" size="0.02" mass="0.1"/></body>
      </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    for _ in range(400):
        mujoco.mj_step(model, data)
    mujoco.mj_forward(model, data)
    plate, box = model.geom("plate").id, model.geom("box").id
    c_total = 0.0
    for i in range(data.ncon):
        con = data.contact[i]
        if {con.geom1, con.geom2} == {plate, box}:
            f = np.zeros(6)
            mujoco.mj_contactForce(model, data, i, f)
            c_total += f[0]
    mx = mjx.put_model(model)
    dx = jax.jit(mjx.forward)(mx, mjx.put_data(model, data))
    got = float(_common.contact_normal_force(dx, [box], [plate]))
    assert got == pytest.approx(c_total, rel=0.02)
    assert got == pytest.approx(0.3 * 9.81, rel=0.03)
    # Order of the two sets does not matter; unrelated geoms carry no force.
    assert float(_common.contact_normal_force(dx, [plate], [box])) == pytest.approx(got, rel=1e-6)
    assert float(_common.contact_normal_force(dx, [model.geom("ball").id], [plate, box])) == 0.0


@pytest.fixture(scope="module")
def stamp_env():
    return env_lib.make_env(get_task("press_stamp"))


def test_press_stamp_initial_conditions_random_and_deterministic(stamp_env):
    task, model, scene = stamp_env.task, stamp_env.mj_model, stamp_env.scene
    sa = _common.free_joint_qpos_adr(model, scene.object_body_ids["stamp"])
    pa = _common.free_joint_qpos_adr(model, scene.object_body_ids["paper"])
    inits = [task.init(jax.random.PRNGKey(k), model, scene) for k in range(12)]
    stamps = np.stack([np.asarray(i.qpos[sa : sa + 3]) for i in inits])
    papers = np.stack([np.asarray(i.qpos[pa : pa + 3]) for i in inits])
    # Opposite sides of the centre line, within the sampling boxes, both sides occur.
    assert np.all(np.sign(stamps[:, 1]) == -np.sign(papers[:, 1]))
    assert set(np.sign(stamps[:, 1])) == {-1.0, 1.0}
    assert np.all((stamps[:, 0] >= press_stamp.STAMP_X[0]) & (stamps[:, 0] <= press_stamp.STAMP_X[1]))
    assert np.all(np.abs(stamps[:, 1]) >= press_stamp.SIDE_Y[0]) and np.all(np.abs(papers[:, 1]) <= press_stamp.SIDE_Y[1])
    assert np.std(stamps[:, 0]) > 0.01 and np.std(papers[:, 0]) > 0.01
    # Unit quaternions with a heading within the allowed range.
    quats = np.stack([np.asarray(i.qpos[sa + 3 : sa + 7]) for i in inits])
    np.testing.assert_allclose(np.linalg.norm(quats, axis=1), 1.0, atol=1e-6)
    assert np.all(np.abs(2 * np.arctan2(quats[:, 3], quats[:, 0])) <= press_stamp.MAX_YAW + 1e-6)
    again = task.init(jax.random.PRNGKey(3), model, scene)
    np.testing.assert_array_equal(np.asarray(again.qpos), np.asarray(inits[3].qpos))
    assert set(inits[0].info) == {"press_force", "max_press_force", "pressed", "lifted", "done"}
    # The arm starts at the scene's home posture.
    arm_adr = list(scene.arms[0].joint_qpos_adr)
    np.testing.assert_allclose(np.asarray(inits[0].qpos)[arm_adr], np.asarray(scene.home_qpos)[arm_adr])


def test_press_stamp_progress_and_success_follow_events(stamp_env):
    task = stamp_env.task
    info = {k: jnp.asarray(v) for k, v in {
        "press_force": 0.0, "max_press_force": 0.0, "pressed": False, "lifted": False, "done": False}.items()}
    assert float(task.progress(info, None)) == 0.0 and not bool(task.success(info, None))
    half = dict(info, lifted=jnp.asarray(True), max_press_force=jnp.asarray(press_stamp.PRESS_THRESHOLD / 2))
    assert float(task.progress(half, None)) == pytest.approx(0.5)
    full = dict(half, max_press_force=jnp.asarray(20.0), pressed=jnp.asarray(True), done=jnp.asarray(True))
    assert float(task.progress(full, None)) == pytest.approx(1.0) and bool(task.success(full, None))


def test_lift_fragile_expert_lifts_without_breaking():
    """Two batches of the expert (4 episodes): lifted, the grip force stayed under the break limit."""
    env = env_lib.make_env(get_task("lift_fragile"))
    expert = experts.make_expert(env)
    run = experts.make_expert_rollout(env, expert, env.task.episode_length, observe=True)
    successes = []
    for start in (0, BATCH):
        keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(start, start + BATCH))
        _, traj = run(keys)
        succ = np.asarray(traj.success[:, -1])
        successes += list(succ)
        peak = np.asarray(traj.info["max_grip_force"][:, -1])
        assert np.all(peak[succ] < lift_fragile.BREAK_FORCE) and np.all(peak[succ] > 1.0)
        assert not np.any(np.asarray(traj.info["broken"][succ, -1]))
        # A successful expert ends in its done phase; the tactile signal shows the held grip.
        assert np.all(np.asarray(traj.phase[succ, -1]) == expert.done_phase)
        assert np.all(np.asarray(traj.tactile[succ, -1, 0, 0]) > 1.0)
        # The squeeze rule closed the gripper only part-way (a full close would break the box).
        assert np.all(np.asarray(traj.action[succ, -1, 6]) > 0.2)
    assert np.mean(successes) >= 0.75


def test_lift_fragile_full_grip_breaks_the_box():
    """The break rule itself: a pad reading above the limit latches ``broken`` and success is lost."""
    task = get_task("lift_fragile")
    env = env_lib.make_env(task)
    init = task.init(jax.random.PRNGKey(0), env.mj_model, env.scene)
    data = mjx.make_data(env.mj_model)
    tac = jnp.zeros((1, 12)).at[0, 6].set(lift_fragile.BREAK_FORCE + 0.5)
    info = task.update_info(init.info, data, tac)
    assert bool(info["broken"]) and float(info["max_grip_force"]) == pytest.approx(lift_fragile.BREAK_FORCE + 0.5)
    info = task.update_info(info, data, jnp.zeros((1, 12)))
    assert bool(info["broken"]) and not bool(task.success(dict(info, lifted=jnp.asarray(True)), data))
    assert float(task.progress(info, data)) == 0.0


# Tasks whose own test file runs this check with task-specific assertions added.
OWN_100_EPISODE_CHECK = {"press_stamp_hidden", "wipe_board", "wipe_board_hidden", "place_dish_rack", "bimanual_lift",
                         "lift_fragile_hidden"}


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n in TASK_NAMES if n not in OWN_100_EPISODE_CHECK])
def test_expert_success_rate_over_100_episodes(name):
    env = env_lib.make_env(get_task(name))
    expert = experts.make_expert(env)
    run = experts.make_expert_rollout(env, expert, env.task.episode_length, observe=False)
    succ = []
    for start in range(0, 100, 20):
        keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(start, start + 20))
        _, traj = run(keys)
        succ += list(np.asarray(traj.success[:, -1]))
    rate = float(np.mean(succ))
    print(f"{name}: expert success {rate:.2%} over {len(succ)} episodes")
    assert rate >= 0.9


def test_action_noise_has_its_scale_and_spares_the_gripper():
    noise = experts.ActionNoise(pos=0.004, rot=0.02)
    draws = jax.vmap(lambda k: noise.sample(k, 2))(jax.random.split(jax.random.PRNGKey(0), 4000))
    np.testing.assert_allclose(np.std(np.asarray(draws), axis=0)[[0, 1, 2, 7]], 0.004, rtol=0.05)
    np.testing.assert_allclose(np.std(np.asarray(draws), axis=0)[[3, 4, 5, 12]], 0.02, rtol=0.05)
    assert float(jnp.abs(draws[:, [6, 13]]).max()) == 0.0  # never the gripper
    with pytest.raises(ValueError, match="pos >= 0"):
        experts.ActionNoise(pos=-1.0)


@pytest.mark.slow  # three expert-rollout compiles (~2 min each on 2 cores)
def test_noisy_expert_rollouts_record_clean_actions_and_draw_noise_per_episode():
    noise = experts.ActionNoise(pos=0.004, rot=0.02)
    env = env_lib.make_env(get_task("lift_fragile"))
    expert = experts.make_expert(env)
    steps = 6
    clean = experts.make_expert_rollout(env, expert, steps, observe=False)
    noisy = experts.make_expert_rollout(env, expert, steps, observe=False, action_noise=noise)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(2))
    final_c, traj_c = clean(keys)
    final_n, traj_n = noisy(keys)
    # the first action is the expert's own at the same reset state: recorded clean
    np.testing.assert_allclose(np.asarray(traj_n.action[:, 0]), np.asarray(traj_c.action[:, 0]), atol=1e-6)
    # what ran was perturbed: the hands end elsewhere, and the expert's later actions react to it
    moved = np.linalg.norm(np.asarray(final_n.data.qpos - final_c.data.qpos), axis=-1)
    assert (moved > 1e-4).all()
    assert not np.allclose(np.asarray(traj_n.action[:, 1:]), np.asarray(traj_c.action[:, 1:]), atol=1e-6)
    # an episode's noise is drawn from its own reset key: the same whatever its batch-mates
    other = jax.vmap(jax.random.PRNGKey)(jnp.array([0, 7]))
    final_o, traj_o = noisy(other)
    np.testing.assert_allclose(np.asarray(traj_o.action[0]), np.asarray(traj_n.action[0]), atol=1e-6)
