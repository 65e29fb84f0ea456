"""Generalization probes (mla_jax.sim.probes): each keeps the base task's episode per key and
changes one thing, as documented: unseen colours the camera sees while depth stays the base's,
an unseen horizontal size whose collision bounds match MuJoCo's own compile of that size, and a
distractor clear of the task's objects and in the camera's view."""
import mla_jax  # noqa: F401
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mla_jax.errors import UnknownNameError
from mla_jax.geometry.camera import project_points
from mla_jax.sim import camera as camera_lib
from mla_jax.sim import probes
from mla_jax.sim.scene import build_scene
from mla_jax.sim.tasks import _common, get_task


def _bound(task):
    """(task, C model, mjx model, scene) with the task bound, as RigEnv builds them."""
    from mujoco import mjx

    xml, scene = build_scene(task.num_arms, task.objects, task.camera)
    model = mujoco.MjModel.from_xml_string(xml)
    task.bind(model, scene)
    return task, model, mjx.put_model(model), scene


@pytest.fixture(scope="module")
def lift():
    return {p: _bound(probes.probe_task(get_task("lift_fragile"), p)) for p in probes.PROBES}


def _init(rig, key):
    task, model, _, scene = rig
    return task.init(jax.random.PRNGKey(key), model, scene)


def test_probes_are_named_and_keep_the_base_task():
    task = probes.probe_task(get_task("press_stamp"), "colour")
    assert (task.name, task.instruction, task.episode_length) == ("press_stamp", "press the stamp onto the paper", 110)
    assert task.press_threshold == 8.0  # the base's attributes read through
    with pytest.raises(UnknownNameError, match="unknown probe 'texture'.*colour, size, distractor"):
        probes.probe_task(get_task("press_stamp"), "texture")
    with pytest.raises(UnknownNameError, match="probe 'size' is defined for the tasks lift_fragile.*not 'wipe_board'"):
        probes.probe_task(get_task("wipe_board"), "size")


def test_scales_fall_in_the_unseen_bands_and_both_occur():
    scales = np.asarray(jax.vmap(probes.sample_scale)(jax.random.split(jax.random.PRNGKey(0), 512)))
    (lo0, hi0), (lo1, hi1) = probes.UNSEEN_SCALES
    in_low, in_high = (scales >= lo0) & (scales <= hi0), (scales >= lo1) & (scales <= hi1)
    assert np.all(in_low | in_high)
    assert 0.4 < in_low.mean() < 0.6


def test_size_probe_bounds_equal_mujocos_compile_of_the_scaled_box(lift):
    task, model, mjx_model, _ = lift["size"]
    init = _init(lift["size"], 3)
    s = float(init.info["probe_scale"])
    fields = task.physics(mjx_model, init.info)
    g = task.ids["probe"]["size_geom"]
    half = np.array([0.02 * s, 0.02 * s, 0.03])
    np.testing.assert_allclose(np.asarray(fields["geom_size"][g]), half, rtol=1e-6)
    # the reference: MuJoCo compiling a box of that size itself
    ref = mujoco.MjModel.from_xml_string(
        f'<mujoco><worldbody><body><freejoint/><geom type="box" size="{half[0]} {half[1]} {half[2]}"/></body>'
        '</worldbody></mujoco>')
    np.testing.assert_allclose(np.asarray(fields["geom_rbound"][g]), ref.geom_rbound[0], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(fields["geom_aabb"][g]), ref.geom_aabb[0], rtol=1e-6, atol=1e-9)
    # every other geom keeps its size; the box rests where the base task puts it
    others = np.arange(model.ngeom) != g
    np.testing.assert_allclose(np.asarray(fields["geom_size"])[others], model.geom_size[others], rtol=1e-6)
    base_task, base_model, _, base_scene = _bound(get_task("lift_fragile"))
    np.testing.assert_array_equal(np.asarray(init.qpos),
                                  np.asarray(base_task.init(jax.random.PRNGKey(3), base_model, base_scene).qpos))


def test_colour_probe_changes_the_look_not_the_geometry(lift):
    task, model, mjx_model, scene = lift["colour"]
    from mujoco import mjx

    init = _init(lift["colour"], 5)
    m = mjx_model.replace(**task.physics(mjx_model, init.info))
    objects = np.asarray(task.ids["probe"]["object_geoms"])
    rgba = np.asarray(m.geom_rgba)
    # each object geom takes a palette colour far from every colour of the nominal scene
    for g in objects:
        assert any(np.allclose(rgba[g, :3], c) for c in probes.UNSEEN_COLOURS)
    nominal = np.concatenate([model.geom_rgba[:, :3], model.mat_rgba[:, :3]])
    palette_gap = np.min(np.linalg.norm(probes.UNSEEN_COLOURS[:, None] - nominal[None], axis=-1))
    assert palette_gap > 0.2
    rest = np.setdiff1d(np.arange(model.ngeom), objects)
    np.testing.assert_array_equal(rgba[rest], model.geom_rgba[rest])
    # rendered from one compiled program (the model is an argument): same depth, other pixels
    d = mjx.forward(mjx_model, mjx.make_data(mjx_model).replace(qpos=init.qpos))
    render = jax.jit(lambda mm, dd: camera_lib.render(mm, dd, scene.main_camera, scene.camera_ids[0]))
    rgb_p, depth_p, _, gid = render(m, d)
    rgb_n, depth_n, _, _ = render(mjx_model, d)
    np.testing.assert_array_equal(np.asarray(depth_p), np.asarray(depth_n))
    on_object = np.isin(np.asarray(gid), objects)
    assert on_object.sum() >= 4
    changed = np.any(np.asarray(rgb_p) != np.asarray(rgb_n), axis=-1)
    np.testing.assert_array_equal(changed, on_object)


def test_distractor_is_clear_of_the_objects_and_in_view(lift):
    task, model, _, scene = lift["distractor"]
    ids = task.ids["probe"]
    box_adr = _common.free_joint_qpos_adr(model, scene.object_body_ids["fragile"])
    base = get_task("lift_fragile")
    _, base_model, _, base_scene = _bound(base)
    base_adr = _common.free_joint_qpos_adr(base_model, base_scene.object_body_ids["fragile"])
    inits = jax.jit(jax.vmap(lambda k: task.init(k, model, scene).qpos))(
        jax.vmap(jax.random.PRNGKey)(jnp.arange(64)))
    base_q = jax.jit(jax.vmap(lambda k: base.init(k, base_model, base_scene).qpos))(
        jax.vmap(jax.random.PRNGKey)(jnp.arange(64)))
    inits, base_q = np.asarray(inits), np.asarray(base_q)
    np.testing.assert_array_equal(inits[:, box_adr:box_adr + 7], base_q[:, base_adr:base_adr + 7])
    dist = inits[:, ids["distractor_adr"]:ids["distractor_adr"] + 3]
    gap = (np.linalg.norm(dist[:, :2] - inits[:, box_adr:box_adr + 2], axis=-1)
           - ids["object_reach"][0] - np.linalg.norm(probes.DISTRACTOR_HALF))
    assert gap.min() >= probes.DISTRACTOR_CLEARANCE - 1e-6
    (x0, y0), (x1, y1) = probes.DISTRACTOR_REGION["lift_fragile"]
    assert np.all((dist[:, 0] >= x0) & (dist[:, 0] <= x1) & (dist[:, 1] >= y0) & (dist[:, 1] <= y1))
    np.testing.assert_allclose(dist[:, 2], probes.DISTRACTOR_HALF[2])
    # its top corners project inside the task camera's image
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    cam, cam_id = scene.main_camera, scene.camera_ids[0]
    h = np.asarray(probes.DISTRACTOR_HALF)
    corners = dist[:, None] + np.array([[sx * h[0], sy * h[1], h[2]] for sx in (-1, 1) for sy in (-1, 1)])
    _, _, visible = project_points(jnp.asarray(corners.reshape(1, -1, 3), jnp.float32),
                                   jnp.asarray(camera_lib.intrinsics(cam))[None],
                                   camera_lib.extrinsics(data, cam_id)[None], (cam.height, cam.width))
    assert np.all(np.asarray(visible))


@pytest.mark.slow  # four expert-rollout compiles and 200 episodes: ~10 min on 2 cores
@pytest.mark.parametrize("task_name", ["lift_fragile", "press_stamp"])
@pytest.mark.parametrize("probe", ["size", "distractor"])
def test_the_expert_still_solves_the_probed_tasks(task_name, probe):
    """The probes change what a policy sees, not what the task asks: the scripted expert (which
    reads the state, not the cameras; colours cannot matter to it) keeps >= 90 % on keys 0..49."""
    from mla_jax.sim.env import make_env
    from mla_jax.sim.experts import make_expert, make_expert_rollout

    env = make_env(probes.probe_task(get_task(task_name), probe))
    run = make_expert_rollout(env, make_expert(env), env.task.episode_length, observe=False, render=False)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(50))
    succ = np.concatenate([np.asarray(run(keys[s:s + 25])[1].success[:, -1]) for s in (0, 25)])
    assert succ.mean() >= 0.9, f"{task_name} + {probe}: expert {succ.sum()} / 50"
