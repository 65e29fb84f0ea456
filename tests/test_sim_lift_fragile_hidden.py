"""lift_fragile_hidden: the hidden crush strength and tied mass per key, the sprung wall that holds
until its strength and then gives (MuJoCo C on the episode's model), the crush rule, and the touch
expert against its touch-blind twin over 100 reset keys (slow)."""
import mla_jax  # noqa: F401
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from c_pinch import pinch_at_home
from mla_jax.evaluation.mujoco_loop import episode_mj_model
from mla_jax.evaluation.report import wilson_interval
from mla_jax.sim import env as env_lib
from mla_jax.sim.tasks import get_task, lift_fragile


@pytest.fixture(scope="module")
def envs():
    return env_lib.make_env(get_task("lift_fragile")), env_lib.make_env(get_task("lift_fragile_hidden"))


def test_same_box_pose_per_key_and_a_log_uniform_crush_strength_with_its_mass(envs):
    base, hidden = envs
    ps = []
    for key in range(64):
        a = base.task.init(jax.random.PRNGKey(key), base.mj_model, base.scene)
        b = hidden.task.init(jax.random.PRNGKey(key), hidden.mj_model, hidden.scene)
        ia, ib = base.task.ids["adr"], hidden.task.ids["adr"]
        np.testing.assert_array_equal(np.asarray(a.qpos[ia:ia + 7]), np.asarray(b.qpos[ib:ib + 7]))  # the same pose
        p = float(b.info["crush_force"])
        assert float(b.info["mass"]) == pytest.approx(lift_fragile.WALL_MASS + lift_fragile.MASS_PER_NEWTON * p)
        ps.append(p)
    lo, hi = lift_fragile.HIDDEN_CRUSH_FORCE
    assert lo <= min(ps) and max(ps) <= hi
    assert np.std(np.log(ps)) == pytest.approx(np.log(hi / lo) / np.sqrt(12), rel=0.2)  # log-uniform
    assert hidden.task.name == "lift_fragile_hidden" and hidden.action_reference == "measured"


def _squeeze_in_c(env, info, steps=40, ramp=0.35e-3):
    """MuJoCo C on the episode's model, gravity off: the box pinched at the home posture, the
    gripper closing ``ramp`` metres a control step. -> (wall-side pad force N, wall travel m) per step"""
    m = episode_mj_model(env, info)
    m.opt.gravity[:] = 0.0
    arm = env.scene.arms[0]
    g = lift_fragile.OBJECT_HALF[0]  # metres of command per finger: just outside contact
    d = pinch_at_home(m, env.scene, env.task.ids["adr"], 0.0, g)
    wall_adr, wall_geom = env.task.ids["wall"].qpos_adr, int(m.geom("fragile_wall").id)
    forces, travel = [], []
    for _ in range(steps):
        g -= ramp
        d.ctrl[arm.gripper_actuator_id] = max(g, 0.0)
        for _ in range(env.substeps):
            mujoco.mj_step(m, d)
        f = 0.0
        for c in range(d.ncon):
            if wall_geom in (d.contact[c].geom1, d.contact[c].geom2):
                out = np.zeros(6)
                mujoco.mj_contactForce(m, d, c, out)
                f += out[0]
        forces.append(f)
        travel.append(d.qpos[wall_adr])
    return np.array(forces), np.array(travel)


def test_the_wall_holds_until_its_crush_strength_then_gives_and_the_box_is_crushed(envs):
    """Closing on the box, the wall stays on its stop (within 0.4 mm) while the pad presses under
    the episode's crush strength, and gives once it presses harder, by millimetres while the force
    rises a fraction of what it did; past CRUSH_TRAVEL the task marks the box broken. Two
    strengths, the weakest and strongest of 64 keys."""
    _, env = envs
    task = env.task
    infos = [task.init(jax.random.PRNGKey(k), env.mj_model, env.scene).info for k in range(64)]
    ps = [float(i["crush_force"]) for i in infos]
    for info in (infos[int(np.argmin(ps))], infos[int(np.argmax(ps))]):
        p = float(info["crush_force"])
        force, travel = _squeeze_in_c(env, info, steps=int(p / 0.1) + 20)
        below = force < 0.9 * p
        assert below.sum() >= 3 and np.all(travel[below] < 4e-4), p
        gave = np.nonzero(travel > 1e-3)[0]
        assert gave.size, p  # it gave
        t = gave[0]
        assert force[t] == pytest.approx(p, abs=0.35), p
        rigid_rise = np.median(np.diff(force[below & (force > 0.3)]))
        rise_after = (force[t + 3] - force[t]) / 3
        assert rise_after < 0.6 * rigid_rise, (p, rise_after, rigid_rise)
    # the crush rule reads the wall's travel
    info = infos[0]
    data = mujoco.MjData(env.mj_model)
    for travel, broken in ((0.5 * lift_fragile.CRUSH_TRAVEL, False), (1.5 * lift_fragile.CRUSH_TRAVEL, True)):
        data.qpos[:] = env.scene.home_qpos
        data.qpos[task.ids["wall"].qpos_adr] = travel
        d = mjx.put_data(env.mj_model, data)
        new = task.update_info(info, d, jnp.zeros((1, 12)))
        assert bool(new["broken"]) == broken and float(new["wall_travel"]) == pytest.approx(travel)


@pytest.mark.slow  # two expert-rollout compiles and 200 episodes: ~8 min on 2 cores
def test_hidden_strength_needs_touch_the_blind_expert_fails_where_the_touch_expert_succeeds(envs):
    """Over reset keys 0..99: the touch expert (squeeze until the wall's pad feels it give, then
    hold 0.8 of that) >= 90 %; the touch-blind twin (the nominal box's grip) at least 30 points
    below, failing at both ends of the range (weak boxes crushed, strong and heavy ones dropped)."""
    from mla_jax.sim.experts import make_expert
    from mla_jax.sim.experts.base import make_expert_rollout
    from mla_jax.sim.experts import lift_fragile as expert_mod

    _, env = envs
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(100))
    out = {}
    for blind in (False, True):
        run = make_expert_rollout(env, make_expert(env, blind=blind), env.task.episode_length, observe=False,
                                  render=False)
        succ, ps, broken = [], [], []
        for start in range(0, 100, 25):
            _, traj = run(keys[start:start + 25])
            succ += list(np.asarray(traj.success[:, -1]))
            ps += list(np.asarray(traj.info["crush_force"][:, 0]))
            broken += list(np.asarray(traj.info["broken"][:, -1]))
        out[blind] = np.asarray(succ), np.asarray(ps), np.asarray(broken)
    (touch, ps, _), (blind, ps_b, broken_b) = out[False], out[True]
    np.testing.assert_allclose(ps, ps_b)
    print(f"lift_fragile_hidden: touch expert {touch.mean():.0%}, touch-blind {blind.mean():.0%} over 100 keys "
          f"(blind upper 95% bound {wilson_interval(int(blind.sum()), 100)[1]:.0%})")
    edges = np.quantile(np.log(lift_fragile.HIDDEN_CRUSH_FORCE), [0.25, 0.5, 0.75])
    quartile = np.digitize(np.log(ps), edges)
    cells = lambda s: [f"{s[quartile == q].sum()}/{(quartile == q).sum()}" for q in range(4)]
    print("by crush-strength quartile: touch", cells(touch), "blind", cells(blind))
    assert touch.mean() >= 0.9
    assert blind.mean() <= touch.mean() - 0.3
    nominal = expert_mod.NOMINAL_CRUSH
    weak, strong = ps < 0.6 * nominal, ps > 1.75 * nominal
    assert weak.any() and strong.any()
    assert not blind[weak].any() and broken_b[weak].all()  # crushed
    assert not blind[strong].any() and not broken_b[strong].any()  # dropped
