"""How much of each task's manipulated object the rig's observation holds: its pixels in the 64 x 64
image and its points in the stored 1024-point cloud and in a 256-point FPS of it (the model's).

The floors are below what every task gave at reset over 16 initial conditions and far above the
old framing and crop (lift_fragile's box: 17 pixels, 2 of 256 points at reset). The slow test
checks one expert episode of lift_fragile throughout: the box stays inside the image and in the
cloud while it is approached, grasped and lifted.
"""
import mla_jax  # noqa: F401
import jax
import mujoco
import numpy as np
import pytest

from mla_jax.geometry import farthest_point_sample, gather_points
from mla_jax.sim import camera
from mla_jax.sim.env import make_env
from mla_jax.sim.tasks import DEFAULT_TASKS, get_task

MANIPULATED = {"press_stamp": "stamp", "lift_fragile": "fragile", "wipe_board": "eraser",
               "place_dish_rack": "plate", "bimanual_lift": "box"}
# task: (pixels, bounding-box rows, columns, points of the stored 1024, points of the FPS-256) at reset.
# Measured minima over 16 resets (8 keys here, 8 held-out expert episodes): lift_fragile 42 px,
# 9 x 5, 166 / 166 points; press_stamp 57, 10 x 7, 222 / 88; wipe_board 45, 9 x 7, 193 / 66;
# place_dish_rack 124, 10 x 14, 495 / 172; bimanual_lift 468, 21 x 35, 1024 / 256. Before (front
# camera at (1.35, 0, 0.65), table kept in the cloud): lift_fragile's box 17 px, 5.6 x 3.5,
# 7.6 / 2.2 points.
FLOORS = {
    "lift_fragile": (35, 7, 4, 120, 120),
    "press_stamp": (45, 8, 6, 180, 70),
    "wipe_board": (38, 7, 5, 150, 50),
    "place_dish_rack": (100, 8, 11, 400, 140),
    "bimanual_lift": (400, 18, 30, 900, 230),
}


def _on_boxes(points, geom_xpos, geom_xmat, model, gids, tol=2e-3):
    """bool[N]: points within ``tol`` of the surface of any of the box geoms ``gids``."""
    hit = np.zeros(len(points), bool)
    for g in gids:
        assert model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
        local = (points - geom_xpos[g]) @ geom_xmat[g].reshape(3, 3)
        q = np.abs(local) - model.geom_size[g]
        sdf = np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)
        hit |= np.abs(sdf) < tol
    return hit


def object_coverage(env, keys, object_name):
    """Per reset key: pixels, bbox (rows, cols), on the border?, stored and FPS-256 points on the object."""
    scene, mx = env.scene, env.mjx_model

    def one(key):
        s = env.reset(key)
        o = env.observe(s)
        gid = camera.render(mx, s.data, scene.main_camera, scene.camera_ids[0])[3]
        c256 = gather_points(o.point_cloud[None], farthest_point_sample(o.point_cloud[None], 256))[0]
        return o.point_cloud, o.num_valid_points, gid, c256, s.data.geom_xpos, s.data.geom_xmat

    cloud, nv, gid, c256, gx, gm = jax.device_get(jax.jit(jax.vmap(one))(keys))
    gids = list(scene.object_geom_ids[object_name])
    out = []
    for b in range(len(keys)):
        mask = np.isin(gid[b], gids)
        r, c = np.nonzero(mask)
        border = np.concatenate([mask[0], mask[-1], mask[:, 0], mask[:, -1]]).any()
        u1024 = np.unique(cloud[b].round(6), axis=0)
        u256 = np.unique(c256[b].round(6), axis=0)
        out.append(dict(
            valid=int(nv[b]), px=int(mask.sum()),
            rows=int(r.max() - r.min() + 1) if mask.any() else 0, cols=int(c.max() - c.min() + 1) if mask.any() else 0,
            border=bool(border),
            pts1024=int(_on_boxes(u1024, gx[b], gm[b], env.mj_model, gids).sum()),
            pts256=int(_on_boxes(u256, gx[b], gm[b], env.mj_model, gids).sum()),
            cloud=cloud[b],
        ))
    return out


@pytest.mark.parametrize("name", DEFAULT_TASKS)  # a variant shares its base task's scene
def test_manipulated_object_fills_image_and_cloud_at_reset(name):
    env = make_env(get_task(name))
    rows = object_coverage(env, jax.random.split(jax.random.PRNGKey(7), 8), MANIPULATED[name])
    print(name, [{k: v for k, v in r.items() if k != "cloud"} for r in rows])
    ws = env.workspace
    for r in rows:
        assert not r["border"], r  # the object lies inside the image
        # The stored cloud holds only points inside the work area above the table.
        assert np.all(r["cloud"] >= np.asarray(ws.low) - 1e-6) and np.all(r["cloud"] <= np.asarray(ws.high) + 1e-6)
        px, rr, cc, p1024, p256 = FLOORS[name]
        assert r["px"] >= px and r["rows"] >= rr and r["cols"] >= cc, r
        assert r["pts1024"] >= p1024 and r["pts256"] >= p256, r


@pytest.mark.slow
def test_lift_fragile_box_stays_in_view_over_an_expert_episode():
    from mla_jax.sim import control
    from mla_jax.sim.experts import initial_expert_state, make_expert

    env = make_env(get_task("lift_fragile"))
    expert = make_expert(env)
    scene, mx = env.scene, env.mjx_model
    gids = list(scene.object_geom_ids["fragile"])

    def step(carry, _):
        sim, es = carry
        o = env.observe(sim)
        seg = camera.render(mx, sim.data, scene.main_camera, scene.camera_ids[0])[3]
        action, es = expert.act(es, sim)
        nxt = env.step(sim, control.clip_action(action))
        return (nxt, es), (o.point_cloud, seg, sim.data.geom_xpos, sim.data.geom_xmat, env.success(nxt))

    @jax.jit
    def run(key):
        carry = (env.reset(key), initial_expert_state())
        return jax.lax.scan(step, carry, None, length=env.episode_length)[1]

    cloud, seg, gx, gm, success = jax.device_get(run(jax.random.PRNGKey(11)))
    assert success[-1]
    for t in range(env.episode_length):
        mask = np.isin(seg[t], gids)
        assert mask.sum() >= 20, (t, mask.sum())  # approached, grasped and lifted: never hidden
        assert not np.concatenate([mask[0], mask[-1], mask[:, 0], mask[:, -1]]).any(), t
        on_box = _on_boxes(np.unique(cloud[t].round(6), axis=0), gx[t], gm[t], env.mj_model, gids)
        assert on_box.sum() >= 40, (t, on_box.sum())
