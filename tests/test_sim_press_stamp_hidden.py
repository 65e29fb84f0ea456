"""press_stamp_hidden: a self-inking stamp whose spring's stiffness is hidden per episode. The
scene per key is press_stamp's, the spring follows each episode's stiffness in C physics, a press
counts only between the threshold and the smudge limit, and (slow) the task needs touch: the
scripted expert that reads its pads succeeds where its touch-blind twins do not."""
import copy

import mla_jax  # noqa: F401
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mla_jax.evaluation.report import wilson_interval
from mla_jax.sim import env as env_lib
from mla_jax.sim.scene import build_scene
from mla_jax.sim.tasks import _common, get_task, press_stamp
from mla_jax.sim.tasks.press_stamp import PressStamp


def _bound(hidden: bool):
    task = PressStamp(hidden_physics=hidden)
    xml, scene = build_scene(task.num_arms, task.objects)
    model = mujoco.MjModel.from_xml_string(xml)
    task.bind(model, scene)
    return task, model, scene


@pytest.fixture(scope="module")
def rigs():
    return _bound(False), _bound(True)


def _stiffness(rig, key):
    task, model, scene = rig
    return float(task.init(jax.random.PRNGKey(key), model, scene).info["spring_stiffness"])


def test_same_scene_per_key_and_a_log_uniform_hidden_stiffness(rigs):
    (task, model, scene), (hidden, hmodel, hscene) = rigs
    assert get_task("press_stamp_hidden").name == hidden.name == "press_stamp_hidden"
    assert hidden.instruction == task.instruction
    # the same mass and look: the stamp weighs what the nominal one does, the face is its own body
    stamp, hstamp = scene.object_body_ids["stamp"], hscene.object_body_ids["stamp"]
    assert hmodel.body_subtreemass[hstamp] == pytest.approx(model.body_subtreemass[stamp])
    for name in ("stamp_face", "stamp_handle", "stamp_knob", "paper_sheet"):
        np.testing.assert_array_equal(model.geom(name).size, hmodel.geom(name).size)
        np.testing.assert_array_equal(model.geom(name).rgba, hmodel.geom(name).rgba)
    assert hmodel.body(int(hmodel.geom("stamp_face").bodyid[0])).name == "stamp_face_body"
    ks = []
    for key in range(64):
        a = task.init(jax.random.PRNGKey(key), model, scene)
        b = hidden.init(jax.random.PRNGKey(key), hmodel, hscene)
        for obj in ("stamp", "paper"):
            qa = _common.free_joint_qpos_adr(model, scene.object_body_ids[obj])
            qb = _common.free_joint_qpos_adr(hmodel, hscene.object_body_ids[obj])
            np.testing.assert_array_equal(np.asarray(a.qpos[qa:qa + 7]), np.asarray(b.qpos[qb:qb + 7]))
        assert float(b.qpos[hidden.ids["spring"].qpos_adr]) == 0.0  # the face at rest
        ks.append(float(b.info["spring_stiffness"]))
    lo, hi = press_stamp.HIDDEN_SPRING_STIFFNESS
    assert lo <= min(ks) and max(ks) <= hi
    assert np.std(np.log(ks)) == pytest.approx(np.log(hi / lo) / np.sqrt(12), rel=0.2)
    assert task.physics(model, a.info) == {}


def _press_on_paper(rig, key, push):
    """C physics on the episode's model: the stamp standing on the paper, pushed down with
    ``push`` N for 1.5 s. -> (mjx.Data, spring compression in metres)."""
    task, model, scene = rig
    init = task.init(jax.random.PRNGKey(key), model, scene)
    m = copy.deepcopy(model)
    for field, value in task.physics(model, init.info).items():
        getattr(m, field)[...] = np.asarray(value)
    data = mujoco.MjData(m)
    data.qpos[:] = np.asarray(init.qpos)
    for a in scene.arms:  # hold the arm where it is
        data.ctrl[list(a.arm_actuator_ids)] = data.qpos[list(a.joint_qpos_adr[:7])]
    sa = _common.free_joint_qpos_adr(model, scene.object_body_ids["stamp"])
    pa = _common.free_joint_qpos_adr(model, scene.object_body_ids["paper"])
    data.qpos[sa:sa + 3] = data.qpos[pa:pa + 3] + [0.0, 0.0, press_stamp.PAPER_HALF[2] + 0.001]
    data.qpos[sa + 3:sa + 7] = data.qpos[pa + 3:pa + 7]
    data.xfrc_applied[scene.object_body_ids["stamp"], 2] = -push
    for _ in range(300):
        mujoco.mj_step(m, data)
    mujoco.mj_forward(m, data)
    return init.info, mjx.put_data(m, data), float(data.qpos[task.ids["spring"].qpos_adr])


def test_the_spring_follows_each_episodes_stiffness_and_the_press_counts_between_the_limits(rigs):
    rig = rigs[1]
    task, model, _ = rig
    ks = {key: _stiffness(rig, key) for key in range(64)}
    soft, stiff = min(ks, key=ks.get), max(ks, key=ks.get)
    assert ks[stiff] / ks[soft] > 6
    weight = 9.81 * model.body_subtreemass[rig[2].object_body_ids["stamp"]]
    face_weight = 9.81 * model.body_mass[model.body("stamp_face_body").id]
    compressions = {}
    for key in (soft, stiff):
        info, data, compression = _press_on_paper(rig, key, 2.5)
        out = task.update_info(info, data, jnp.zeros((1, 12)))
        force = float(out["press_force"])
        assert force == pytest.approx(2.5 + weight, rel=0.02), key  # all of it through the face
        assert force == pytest.approx(press_stamp.SPRING_PRELOAD + ks[key] * compression + face_weight, rel=0.03), key
        assert not bool(out["pressed"]) and not bool(out["smudged"])  # 3.3 N: under the threshold
        compressions[key] = compression
    assert compressions[soft] / compressions[stiff] == pytest.approx(ks[stiff] / ks[soft], rel=0.05)
    # 5.3 N presses on either spring; the softest is then short of its stop
    info, data, c = _press_on_paper(rig, soft, 4.5)
    out = task.update_info(info, data, jnp.zeros((1, 12)))
    assert bool(out["pressed"]) and not bool(out["smudged"]) and c < press_stamp.SPRING_TRAVEL
    # past the smudge limit the print is spoiled, whatever comes after
    info, data, _ = _press_on_paper(rig, stiff, press_stamp.HIDDEN_PRESS_BAND[1] + 1.0)
    out = task.update_info(info, data, jnp.zeros((1, 12)))
    assert bool(out["pressed"]) and bool(out["smudged"])
    done = dict(out, done=jnp.asarray(True), lifted=jnp.asarray(True))
    assert not bool(task.success(done, None)) and float(task.progress(done, None)) == 0.0
    clean = dict(done, smudged=jnp.asarray(False))
    assert bool(task.success(clean, None)) and float(task.progress(clean, None)) == pytest.approx(1.0)


@pytest.mark.slow  # three expert-rollout compiles and 300 episodes: ~15 min on 2 cores
def test_hidden_spring_needs_touch_the_blind_experts_fail_where_the_touch_expert_succeeds():
    """Reset keys 0..99: the touch expert (the press read from its pads' shear) >= 90 %; both
    touch-blind ones at least 30 points below: the one pressing to the nominal spring's compression
    (exact poses) fails on the softest and stiffest springs, the one stepping down by command for a
    fixed time on the stiff ones (the task's actions add to the commanded pose, so a held step does
    not settle at one force); the pads' reading tracks the press force."""
    from mla_jax.sim.experts import make_expert, make_expert_rollout
    from mla_jax.sim.experts import press_stamp as expert_mod

    env = env_lib.make_env(get_task("press_stamp_hidden"))
    assert env.action_reference == "command"
    weight = float(env.mj_model.body_subtreemass[env.scene.object_body_ids["stamp"]]) * 9.81
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(100))
    rates, outcomes = {}, {}
    for blind in (False, "depth", "offset"):
        run = make_expert_rollout(env, make_expert(env, blind=blind), env.task.episode_length, observe=False,
                                  render=False)
        succ, ks, gaps = [], [], []
        for start in range(0, 100, 25):
            _, traj = run(keys[start:start + 25])
            succ += list(np.asarray(traj.success[:, -1]))
            ks += list(np.asarray(traj.info["spring_stiffness"][:, 0]))
            tac, force = np.asarray(traj.tactile), np.asarray(traj.info["press_force"])
            pressing = (np.asarray(traj.phase) == 6) & (force > 2.0)
            gaps.append(np.abs(weight - tac[:, :, 0, 4] - tac[:, :, 0, 10] - force)[pressing])
        rates[blind], outcomes[blind] = float(np.mean(succ)), (np.asarray(succ), np.asarray(ks))
        if not blind:
            gaps = np.concatenate(gaps)
            assert np.median(gaps) < 0.1 and np.percentile(gaps, 90) < 0.5
    for rule in ("depth", "offset"):
        np.testing.assert_allclose(outcomes[rule][1], outcomes[False][1])  # the same hidden springs for all
        print(f"press_stamp_hidden: touch expert {rates[False]:.0%}, touch-blind ({rule}) {rates[rule]:.0%} over 100 "
              f"keys (blind upper 95% bound {wilson_interval(int(outcomes[rule][0].sum()), 100)[1]:.0%})")
        assert rates[rule] <= rates[False] - 0.3
    assert rates[False] >= 0.9
    k_nom = expert_mod.NOMINAL_STIFFNESS
    depth_succ, ks = outcomes["depth"]
    assert not depth_succ[ks < 0.5 * k_nom].any() and not depth_succ[ks > 2.0 * k_nom].any()
    offset_succ, _ = outcomes["offset"]
    assert not offset_succ[ks > 2.0 * k_nom].any()
