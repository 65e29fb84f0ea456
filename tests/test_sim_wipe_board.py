"""wipe_board: initial conditions, the force-band clearing rule (synthetic and on MuJoCo physics),
progress/success, and the scripted expert's 100-episode success rate (slow)."""
import copy

import mla_jax  # noqa: F401
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from c_pinch import pinch_at_home
from mla_jax.evaluation.report import wilson_interval
from mla_jax.sim import env as env_lib
from mla_jax.sim.experts.base import make_expert_rollout
from mla_jax.sim.experts.wipe_board import make_expert
from mla_jax.sim.scene import build_scene
from mla_jax.sim.tasks import get_task, wipe_board
from mla_jax.sim.tasks.wipe_board import WipeBoard


@pytest.fixture(scope="module")
def rig():
    """The task bound to its compiled MuJoCo model (no MJX compile)."""
    task = WipeBoard()
    xml, scene = build_scene(task.num_arms, task.objects)
    model = mujoco.MjModel.from_xml_string(xml)
    task.bind(model, scene)
    return task, model, scene


def _info(task, model, scene, key=0):
    return task.init(jax.random.PRNGKey(key), model, scene).info


def test_initial_conditions_random_deterministic_and_in_bounds(rig):
    task, model, scene = rig
    ids = task.ids
    ea = ids["eraser_adr"]
    bx, by, bz, byaw = ids["board_adr"]
    inits = [task.init(jax.random.PRNGKey(k), model, scene) for k in range(16)]
    q = np.stack([np.asarray(i.qpos) for i in inits])
    eraser, board = q[:, ea : ea + 3], q[:, [bx, by]]
    # Opposite sides of the centre line; both sides occur; inside the sampling boxes.
    assert np.all(np.sign(eraser[:, 1]) == -np.sign(board[:, 1]))
    assert set(np.sign(board[:, 1])) == {-1.0, 1.0}
    assert np.all((board[:, 0] >= wipe_board.BOARD_X[0]) & (board[:, 0] <= wipe_board.BOARD_X[1]))
    assert np.all((np.abs(board[:, 1]) >= wipe_board.BOARD_SIDE_Y[0]) & (np.abs(board[:, 1]) <= wipe_board.BOARD_SIDE_Y[1]))
    assert np.all((eraser[:, 0] >= wipe_board.ERASER_X[0]) & (eraser[:, 0] <= wipe_board.ERASER_X[1]))
    assert np.all((np.abs(eraser[:, 1]) >= wipe_board.ERASER_SIDE_Y[0]) & (np.abs(eraser[:, 1]) <= wipe_board.ERASER_SIDE_Y[1]))
    assert np.all(eraser[:, 2] == 0.0)
    top = q[:, bz]
    assert np.all((top >= wipe_board.BOARD_TOP_Z[0]) & (top <= wipe_board.BOARD_TOP_Z[1]))
    assert np.all(np.abs(q[:, byaw]) <= wipe_board.BOARD_MAX_YAW)
    quats = q[:, ea + 3 : ea + 7]
    np.testing.assert_allclose(np.linalg.norm(quats, axis=1), 1.0, atol=1e-6)
    assert np.all(np.abs(2 * np.arctan2(quats[:, 3], quats[:, 0])) <= wipe_board.ERASER_MAX_YAW + 1e-6)
    for col in (eraser[:, 0], board[:, 0], top, q[:, byaw]):
        assert np.std(col) > 0.2 * (col.max() - col.min()) > 0
    # Deterministic per key; the arm at home; nothing wiped yet.
    again = task.init(jax.random.PRNGKey(5), model, scene)
    np.testing.assert_array_equal(np.asarray(again.qpos), q[5])
    arm = list(scene.arms[0].joint_qpos_adr)
    np.testing.assert_allclose(q[0, arm], np.asarray(scene.home_qpos)[arm])
    info = inits[0].info
    assert set(info) == {"press_force", "max_press_force", "wipe_steps", "cleared", "last_xy", "lifted", "scratched"}
    assert info["wipe_steps"].shape == (wipe_board.NUM_CELLS,) and not np.any(np.asarray(info["cleared"]))
    np.testing.assert_allclose(np.asarray(info["last_xy"]), eraser[0, :2])


def test_cells_lie_on_the_board_along_its_heading(rig):
    task, model, scene = rig
    data = mujoco.MjData(model)
    data.qpos[:] = np.asarray(task.init(jax.random.PRNGKey(2), model, scene).qpos)
    mujoco.mj_forward(model, data)
    cells = np.asarray(task.cell_centres_world(mjx.put_data(model, data)))
    for k in range(wipe_board.NUM_CELLS):
        np.testing.assert_allclose(cells[k], data.geom_xpos[model.geom(f"board_cell{k}").id][:2], atol=1e-5)
    step = cells[1] - cells[0]
    assert np.linalg.norm(step) == pytest.approx(wipe_board.CELL_PITCH, abs=1e-5)
    bx, by, bz, byaw = task.ids["board_adr"]
    assert np.arctan2(step[1], step[0]) == pytest.approx(data.qpos[byaw], abs=1e-4)
    # Cell markers sit on the board's top face.
    top = data.geom_xpos[model.geom("board_cell0").id][2] - model.geom("board_cell0").size[2]
    assert top == pytest.approx(data.qpos[bz], abs=1e-6)


def _wipe(task, info, force, cell, steps, stride=0.004):
    """``steps`` control steps of sliding back and forth over ``cell`` at ``force``."""
    centre, yaw = jnp.array([0.5, 0.1]), jnp.asarray(0.3)
    axis = jnp.array([jnp.cos(yaw), jnp.sin(yaw)])
    base = centre + wipe_board.CELL_CENTRES[cell] * axis
    info = dict(info, last_xy=base + stride * 0.5 * axis)  # where the felt was the step before
    for t in range(steps):
        xy = base + (stride if t % 2 else -stride) * 0.5 * axis
        info = task.clear_rule(info, jnp.asarray(force, jnp.float32), xy, centre, yaw)
    return info


def test_clear_rule_needs_force_in_band_sliding_and_position(rig):
    task, model, scene = rig
    info0 = _info(task, model, scene)
    n = wipe_board.CLEAR_STEPS
    mid = 0.5 * (wipe_board.FORCE_LOW + wipe_board.FORCE_HIGH)
    # Too light and too hard: no progress even after many steps.
    for force in (0.5 * wipe_board.FORCE_LOW, wipe_board.FORCE_LOW - 0.1, wipe_board.FORCE_HIGH + 0.1, 1.5 * wipe_board.FORCE_HIGH):
        info = _wipe(task, info0, force, 1, 4 * n)
        assert np.all(np.asarray(info["wipe_steps"]) == 0) and not np.any(np.asarray(info["cleared"])), force
    # In band: one wipe step per control step on that cell only, cleared after CLEAR_STEPS.
    info = _wipe(task, info0, mid, 1, n - 1)
    np.testing.assert_array_equal(np.asarray(info["wipe_steps"]), [0, n - 1, 0])
    assert not np.any(np.asarray(info["cleared"]))
    info = _wipe(task, info, mid, 1, 1)
    np.testing.assert_array_equal(np.asarray(info["cleared"]), [False, True, False])
    assert float(info["press_force"]) == pytest.approx(mid)
    # Pressing without sliding does not wipe.
    still = _wipe(task, info0, mid, 0, 2 * n, stride=0.0)
    assert np.all(np.asarray(still["wipe_steps"]) == 0)
    still = _wipe(task, info0, mid, 0, 2 * n, stride=0.5 * wipe_board.MIN_SLIDE)
    assert np.all(np.asarray(still["wipe_steps"]) == 0)
    # Off the row (beside the cells): nothing.
    centre, yaw = jnp.array([0.5, 0.1]), jnp.asarray(0.0)
    off = info0
    for t in range(2 * n):
        xy = centre + jnp.array([0.004 * (t % 2), wipe_board.CELL_HALF + 0.005])
        off = task.clear_rule(off, jnp.asarray(mid), xy, centre, yaw)
    assert np.all(np.asarray(off["wipe_steps"]) == 0)
    # Cleared cells stay cleared; scratching latches and fails the episode.
    assert not bool(info["scratched"]) and float(task.progress(info, None)) > 0
    scratched = task.clear_rule(info, jnp.asarray(wipe_board.SCRATCH_FORCE + 1.0), jnp.array([0.0, 0.0]), centre, yaw)
    scratched = task.clear_rule(scratched, jnp.asarray(0.0), jnp.array([0.0, 0.0]), centre, yaw)
    assert bool(scratched["scratched"]) and bool(scratched["cleared"][1])
    assert float(scratched["max_press_force"]) == pytest.approx(wipe_board.SCRATCH_FORCE + 1.0)
    everything = dict(scratched, cleared=jnp.ones(3, bool), wipe_steps=jnp.full(3, float(n)))
    assert not bool(task.success(everything, None)) and float(task.progress(everything, None)) == 0.0


def test_progress_and_success_follow_cells(rig):
    task, model, scene = rig
    info = _info(task, model, scene)
    n = wipe_board.CLEAR_STEPS
    assert float(task.progress(info, None)) == 0.0 and not bool(task.success(info, None))
    lifted = dict(info, lifted=jnp.asarray(True))
    assert float(task.progress(lifted, None)) == pytest.approx(0.1)
    partial = dict(lifted, wipe_steps=jnp.array([n, 1.0, 0.0]), cleared=jnp.array([True, False, False]))
    assert float(task.progress(partial, None)) == pytest.approx(0.1 + 0.9 * (1 + 1 / n) / 3)
    assert not bool(task.success(partial, None))
    done = dict(lifted, wipe_steps=jnp.array([n + 2.0, n, n]), cleared=jnp.ones(3, bool))
    assert float(task.progress(done, None)) == pytest.approx(1.0) and bool(task.success(done, None))


def _press_on_cell(task, model, scene, push, key=1):
    """MuJoCo C physics: the eraser standing on cell 1, pushed down on its handle with ``push``
    newtons for 1.5 s; -> (mjx.Data of the final state, felt compression in metres, how far the
    board's top sank in metres)."""
    data = mujoco.MjData(model)
    data.qpos[:] = np.asarray(task.init(jax.random.PRNGKey(key), model, scene).qpos)
    for a in scene.arms:  # hold the arm where it is
        data.ctrl[list(a.arm_actuator_ids)] = data.qpos[list(a.joint_qpos_adr[:7])]
    mujoco.mj_forward(model, data)
    cell = np.asarray(task.cell_centres_world(mjx.put_data(model, data)))[1]
    adr = task.ids["eraser_adr"]
    data.qpos[adr : adr + 3] = [cell[0], cell[1], data.qpos[task.ids["board_adr"][2]] + 0.001]
    top = float(data.qpos[task.ids["board_adr"][2]])
    data.xfrc_applied[task.ids["eraser"], 2] = -push
    for _ in range(300):
        mujoco.mj_step(model, data)
    mujoco.mj_forward(model, data)
    sink = top - float(data.qpos[task.ids["board_adr"][2]])
    return mjx.put_data(model, data), float(data.qpos[task.ids["spring_adr"]]), sink


def test_felt_spring_sets_the_force_and_update_info_applies_the_band(rig):
    """Physics: pushes below, inside and above the band give the spring's force on the board, and
    ``update_info`` (with the felt having slid since the last step) counts only the one in band."""
    task, model, scene = rig
    weight = 9.81 * sum(model.body_mass[b] for b in (task.ids["eraser"], task.ids["felt_body"]))
    info0 = _info(task, model, scene)
    results = {}
    for push in (0.5, 4.0, 14.0, 40.0):
        data, compression, sink = _press_on_cell(task, model, scene, push)
        # The damped, gravity-compensated board holds: it sinks under 1 mm even under 40 N for 1.5 s.
        assert 0.0 <= sink < (2e-4 if push <= 4.0 else 1e-3), (push, sink)
        felt = np.asarray(task.felt_xy(data))
        info = dict(info0, last_xy=jnp.asarray(felt + [0.003, 0.0], jnp.float32))
        info = task.update_info(info, data, jnp.zeros((1, 12)))
        results[push] = (float(info["press_force"]), compression, np.asarray(info["wipe_steps"]), bool(info["scratched"]))
        # All of the push and the weight go through the felt into the board.
        assert results[push][0] == pytest.approx(push + weight, rel=0.02), push
    # Below the travel the spring's law holds: preload + stiffness * compression (+ the felt's weight).
    felt_weight = 9.81 * model.body_mass[task.ids["felt_body"]]
    f, c = results[4.0][0], results[4.0][1]
    assert f == pytest.approx(wipe_board.FELT_PRELOAD + wipe_board.FELT_STIFFNESS * c + felt_weight, rel=0.03)
    np.testing.assert_array_equal(results[0.5][2], [0, 0, 0])  # too light
    np.testing.assert_array_equal(results[4.0][2], [0, 1, 0])  # in band: one wipe step on cell 1
    np.testing.assert_array_equal(results[14.0][2], [0, 0, 0])  # too hard: bottomed out
    assert results[14.0][1] >= wipe_board.FELT_TRAVEL  # the felt bottomed out
    assert not results[14.0][3] and results[40.0][3]  # scratched only past SCRATCH_FORCE
    # The band lies strictly inside the spring's travel: it takes some compression to reach it,
    # and it ends before the felt bottoms out.
    top_of_travel = wipe_board.FELT_PRELOAD + wipe_board.FELT_STIFFNESS * wipe_board.FELT_TRAVEL + felt_weight
    assert weight < wipe_board.FELT_PRELOAD + felt_weight < wipe_board.FORCE_LOW
    assert wipe_board.FORCE_HIGH < top_of_travel < wipe_board.SCRATCH_FORCE


@pytest.fixture(scope="module")
def hidden_rig():
    task = WipeBoard(hidden_physics=True)
    xml, scene = build_scene(task.num_arms, task.objects)
    model = mujoco.MjModel.from_xml_string(xml)
    task.bind(model, scene)
    return task, model, scene


def test_hidden_variant_keeps_the_scene_and_draws_a_felt_stiffness_per_key(rig, hidden_rig):
    task, model, scene = rig
    hidden, hmodel, hscene = hidden_rig
    assert get_task("wipe_board_hidden").name == hidden.name == "wipe_board_hidden"
    assert hidden.instruction == task.instruction and hidden.force_band == wipe_board.HIDDEN_FORCE_BAND
    ks = []
    for key in range(64):
        a = task.init(jax.random.PRNGKey(key), model, scene)
        b = hidden.init(jax.random.PRNGKey(key), hmodel, hscene)
        np.testing.assert_array_equal(np.asarray(a.qpos), np.asarray(b.qpos))  # the same scene per key
        ks.append(float(b.info["felt_stiffness"]))
    lo, hi = wipe_board.HIDDEN_FELT_STIFFNESS
    logs = np.log(ks)
    assert lo <= min(ks) and max(ks) <= hi
    # log-uniform: the log's spread is that of a uniform over [log lo, log hi] (std = width / sqrt(12))
    assert np.std(logs) == pytest.approx(np.log(hi / lo) / np.sqrt(12), rel=0.2)
    assert float(hidden.init(jax.random.PRNGKey(3), hmodel, hscene).info["felt_stiffness"]) == ks[3]
    assert set(task.physics(model, a.info)) == {"geom_rgba"}  # the nominal task's: only the cells' colours


def _pushed_up_the_grip(task, push, seconds=2.0):
    """MuJoCo C: the eraser pinched at the home posture (the gripper closed, gravity on), pushed up
    by ``push`` newtons from t = 1 s. -> (mm the handle slid up the grip in the last second, the
    newtons the lip presses on the pads at the end)"""
    env = env_lib.make_env(task)
    m, arm = env.mj_model, env.scene.arms[0]
    d = pinch_at_home(m, env.scene, task.ids["eraser_adr"], wipe_board.GRASP_HEIGHT, 0.0,
                      quat=np.array([1.0, 0.0, 0.0, 0.0]))
    tcp, eraser = arm.tcp_site_id, task.ids["eraser"]
    rel = lambda: d.xpos[eraser, 2] - d.site_xpos[tcp, 2]
    steps = int(round(1.0 / m.opt.timestep))
    for _ in range(steps):
        mujoco.mj_step(m, d)
    d.xfrc_applied[eraser, 2] = push
    for _ in range(int(round((seconds - 1.0) / m.opt.timestep)) - steps):
        mujoco.mj_step(m, d)
    before = rel()
    for _ in range(steps):
        mujoco.mj_step(m, d)
    pads = {arm.left_pad_geom_id, arm.right_pad_geom_id}
    lip = int(m.geom("eraser_lip").id) if task.hidden_physics else -1
    on_pads = 0.0
    for c in range(d.ncon):
        con = d.contact[c]
        if lip in (con.geom1, con.geom2) and ({int(con.geom1), int(con.geom2)} & pads):
            f = np.zeros(6)
            mujoco.mj_contactForce(m, d, c, f)
            on_pads += f[0]
    return (rel() - before) * 1e3, on_pads


def test_hidden_eraser_lip_stops_the_handle_sliding_up_the_grip_on_the_pads():
    """Pushed up at 6 N (the top of the band), the base eraser's handle keeps creeping up the
    pinch (soft-contact friction: mm/s); wipe_board_hidden's stops within 3 s on its lip, and
    the lip then bears on the pads (so the pads' readings include the push)."""
    base_slide, _ = _pushed_up_the_grip(WipeBoard(), 6.0, seconds=3.0)
    lip_slide, lip_force = _pushed_up_the_grip(WipeBoard(hidden_physics=True), 6.0, seconds=3.0)
    assert base_slide > 3.0  # mm in a second
    assert abs(lip_slide) < 0.2
    assert lip_force > 1.0  # newtons of the push on the pads' bottom edges


def test_wiped_cells_fade_to_the_board_in_the_camera():
    """The episode model's cell colours follow the wipe steps, and the camera sees them: a cleared
    cell's pixels are the board's, a marked one's stay dark, a cell wiped one step of three lies
    a third of the way between."""
    from mla_jax.sim import camera as camera_lib

    task = WipeBoard()
    xml, scene = build_scene(task.num_arms, task.objects, task.camera)
    model = mujoco.MjModel.from_xml_string(xml)
    task.bind(model, scene)
    init = task.init(jax.random.PRNGKey(2), model, scene)
    n = wipe_board.CLEAR_STEPS
    info = dict(init.info, wipe_steps=jnp.array([n + 1.0, 1.0, 0.0]), cleared=jnp.array([True, False, False]))
    m = mjx.put_model(model)
    d = mjx.put_data(model, mujoco.MjData(model)).replace(qpos=jnp.asarray(init.qpos))
    d = mjx.camlight(m, mjx.kinematics(m, d))  # poses and the camera
    render = jax.jit(lambda m, d: camera_lib.render(m, d, scene.main_camera, scene.camera_ids[0]))
    rgb, _, _, gid = (np.asarray(x) for x in render(m.replace(**task.physics(m, info)), d))
    rgb0 = np.asarray(render(m.replace(**task.physics(m, init.info)), d)[0])
    cells = task.ids["cells"]
    colour = lambda image, g: image[gid == g].mean(0)
    assert all((gid == g).sum() >= 4 for g in cells)  # each cell is seen
    # the renderer shades a colour by a factor of the surface's normal: on the same top face the
    # colours' ratio is the painted colours' (a hand-worked lerp for the partly wiped cell)
    ratio = lambda g: colour(rgb, g) / colour(rgb0, g)
    cell, board = np.array(wipe_board.CELL_RGBA[:3]), np.array(wipe_board.BOARD_RGBA[:3])
    np.testing.assert_allclose(ratio(cells[0]), board / cell, rtol=1e-4)
    np.testing.assert_allclose(ratio(cells[1]), ((n - 1) * cell + board) / n / cell, rtol=1e-4)
    np.testing.assert_allclose(ratio(cells[2]), 1.0, rtol=1e-6)  # untouched
    # a cleared cell looks like the board's top face (most of the board's pixels)
    top = lambda g: np.median(rgb[gid == g], 0)  # (a cell's few side pixels are shaded darker)
    np.testing.assert_allclose(top(cells[0]), top(task.ids["board_surface"]), atol=1e-3)


def test_hidden_felt_spring_follows_the_episodes_stiffness(hidden_rig):
    """C physics on the episode's model (``task.physics`` fields): a 3 N push compresses the felt to
    preload + k c (+ its weight) with each episode's own k, steadily (a stiff felt at the nominal
    spring dynamics bounced the free eraser); the softest and stiffest keys of 64."""
    task, model, scene = hidden_rig
    ks = {key: float(task.init(jax.random.PRNGKey(key), model, scene).info["felt_stiffness"]) for key in range(64)}
    soft, stiff = min(ks, key=ks.get), max(ks, key=ks.get)
    assert ks[stiff] / ks[soft] > 6
    felt_weight = 9.81 * model.body_mass[task.ids["felt_body"]]
    compressions = {}
    for key in (soft, stiff):
        episode = copy.deepcopy(model)
        for field, value in task.physics(model, task.init(jax.random.PRNGKey(key), model, scene).info).items():
            getattr(episode, field)[...] = np.asarray(value)
        data, compression, _ = _press_on_cell(task, episode, scene, 3.0, key=key)
        info = task.update_info(_info(task, model, scene, key), data, jnp.zeros((1, 12)))
        assert float(info["press_force"]) == pytest.approx(
            wipe_board.FELT_PRELOAD + ks[key] * compression + felt_weight, rel=0.03), key
        compressions[key] = compression
    assert compressions[soft] / compressions[stiff] == pytest.approx(ks[stiff] / ks[soft], rel=0.05)


def test_episode_models_carry_the_hidden_felt_in_mjx_and_in_c():
    """``RigEnv.episode_model`` (MJX) and the C loop's ``episode_mj_model`` both give the episode
    its own felt and leave the scene's model alone; the nominal task's episode model differs from
    the scene's in its cells' colours only."""
    from mla_jax.evaluation.mujoco_loop import episode_mj_model

    env = env_lib.make_env(get_task("wipe_board_hidden"))
    ids = env.task.ids
    info = env.task.init(jax.random.PRNGKey(4), env.mj_model, env.scene).info
    k = float(info["felt_stiffness"])
    mx, mc = env.episode_model(info), episode_mj_model(env, info)
    for m in (mx, mc):
        assert float(m.jnt_stiffness[ids["spring"].joint]) == pytest.approx(k)
        assert float(m.qpos_spring[ids["spring_adr"]]) == pytest.approx(-wipe_board.FELT_PRELOAD / k)
    np.testing.assert_allclose(np.asarray(mx.dof_armature), mc.dof_armature, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(mx.dof_damping), mc.dof_damping, rtol=1e-6)
    assert env.mj_model.jnt_stiffness[ids["spring"].joint] == wipe_board.FELT_STIFFNESS  # untouched
    nominal = env_lib.make_env(WipeBoard())
    info0 = nominal.task.init(jax.random.PRNGKey(4), nominal.mj_model, nominal.scene).info
    assert set(nominal.task.physics(nominal.mjx_model, info0)) == {"geom_rgba"}
    wiped = dict(info0, wipe_steps=jnp.array([wipe_board.CLEAR_STEPS, 0.0, 0.0]))
    mx, mc = nominal.episode_model(wiped), episode_mj_model(nominal, wiped)
    cells = nominal.task.ids["cells"]
    for m in (np.asarray(mx.geom_rgba), mc.geom_rgba):
        np.testing.assert_allclose(m[cells[0]], wipe_board.BOARD_RGBA, rtol=1e-6)  # the cleared cell
        np.testing.assert_allclose(m[cells[1]], wipe_board.CELL_RGBA, rtol=1e-6)
        rest = np.setdiff1d(np.arange(len(m)), cells)
        np.testing.assert_array_equal(m[rest], nominal.mj_model.geom_rgba[rest])
    np.testing.assert_allclose(nominal.mj_model.geom_rgba[cells[0]], wipe_board.CELL_RGBA, rtol=1e-6)  # untouched


def test_hidden_variant_clears_only_inside_its_narrower_band(rig, hidden_rig):
    task, hidden = rig[0], hidden_rig[0]
    lo, hi = wipe_board.HIDDEN_FORCE_BAND
    assert wipe_board.FORCE_LOW < lo < hi < wipe_board.FORCE_HIGH
    n = wipe_board.CLEAR_STEPS
    for force, nominal, narrow in ((lo - 0.2, n, 0), (0.5 * (lo + hi), n, n), (hi + 0.2, n, 0)):
        for t, expected in ((task, nominal), (hidden, narrow)):
            info = _wipe(t, _info(*rig), force, 1, n)
            assert float(info["wipe_steps"][1]) == expected, (t.name, force)


@pytest.mark.slow
def test_expert_success_rate_over_100_episodes():
    env = env_lib.make_env(WipeBoard())
    expert = make_expert(env)
    run = make_expert_rollout(env, expert, env.task.episode_length, observe=False)
    succ, peak = [], []
    for start in range(0, 100, 20):
        keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(start, start + 20))
        _, traj = run(keys)
        succ += list(np.asarray(traj.success[:, -1]))
        peak += list(np.asarray(traj.info["max_press_force"][:, -1]))
    rate = float(np.mean(succ))
    print(f"wipe_board: expert success {rate:.2%} over {len(succ)} episodes; peak felt force {np.max(peak):.1f} N")
    assert rate >= 0.9
    assert np.max(peak) < wipe_board.SCRATCH_FORCE


@pytest.mark.slow  # three expert-rollout compiles and 300 episodes: ~15 min on 2 cores
def test_hidden_stiffness_needs_touch_the_blind_experts_fail_where_the_touch_expert_succeeds():
    """wipe_board_hidden over reset keys 0..99: the touch expert (its force read from the pads'
    shear) >= 90 %; both touch-blind twins (depth: the nominal felt's compression from exact
    poses; offset: the nominal felt's press command from first contact) at least 30 points below;
    the pads' reading tracks the felt/board force while wiping."""
    from mla_jax.sim.experts import make_expert as make_task_expert
    from mla_jax.sim.experts import wipe_board as expert_mod

    env = env_lib.make_env(get_task("wipe_board_hidden"))
    assert env.action_reference == "command"
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(100))
    rates, outcomes = {}, {}
    for blind in (False, "depth", "offset"):
        run = make_expert_rollout(env, make_task_expert(env, blind=blind), env.task.episode_length, observe=False,
                                  render=False)
        succ, force, est, wiping, ks = [], [], [], [], []
        for start in range(0, 100, 25):
            _, traj = run(keys[start:start + 25])
            succ += list(np.asarray(traj.success[:, -1]))
            ks += list(np.asarray(traj.info["felt_stiffness"][:, 0]))
            tac = np.asarray(traj.tactile)
            force.append(np.asarray(traj.info["press_force"]))
            est.append(float(env.mj_model.body_subtreemass[env.scene.object_body_ids["eraser"]]) * 9.81
                       - tac[:, :, 0, 4] - tac[:, :, 0, 10])
            wiping.append(np.asarray(traj.phase) == 7)
        rates[blind] = float(np.mean(succ))
        outcomes[blind] = np.asarray(succ), np.asarray(ks)
        if not blind:
            f, e, w = (np.concatenate(x) for x in (force, est, wiping))
            assert np.median(np.abs(f[w] - e[w])) < 0.05 and np.percentile(np.abs(f[w] - e[w]), 95) < 0.3
            lo, hi = wipe_board.HIDDEN_FORCE_BAND
            assert lo + 0.5 < np.median(f[w]) < hi - 0.5
    assert rates[False] >= 0.9
    k_nom = expert_mod.NOMINAL_STIFFNESS
    for rule in ("depth", "offset"):
        blind_succ, ks = outcomes[rule]
        np.testing.assert_allclose(ks, outcomes[False][1])  # the same hidden felts for all
        print(f"wipe_board_hidden: touch expert {rates[False]:.0%}, touch-blind ({rule}) {rates[rule]:.0%} over 100 "
              f"keys (blind upper 95% bound {wilson_interval(int(blind_succ.sum()), 100)[1]:.0%})")
        assert rates[rule] <= rates[False] - 0.3
        # a press set for the nominal felt fails on the stiffest felts (too hard)
        assert not blind_succ[ks > 2.0 * k_nom].any()
