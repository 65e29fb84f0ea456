"""Ray-cast camera: depth vs known geometry and C mj_ray, OpenCV intrinsics/extrinsics, shading, point cloud."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mla_jax.geometry import unproject_depth
from mla_jax.sim import camera
from mla_jax.sim.scene import CameraSpec, _lookat_xyaxes

CAM = CameraSpec(name="front", pos=(0.9, 0.3, 0.5), lookat=(0.0, 0.0, 0.05), fovy=50.0, height=48, width=64)
BOX_POS, BOX_HALF = np.array([0.0, 0.0, 0.05]), np.array([0.1, 0.08, 0.05])
SPHERE_POS, SPHERE_R = np.array([0.05, -0.2, 0.06]), 0.06


def _xml():
    xy = " ".join(f"{v:.6g}" for v in _lookat_xyaxes(CAM.pos, CAM.lookat))
    return f"""
<mujoco>
  <asset><material name="grey" rgba="0.5 0.5 0.5 1"/></asset>
  <worldbody>
    <geom name="floor" type="box" size="1 1 0.01" pos="0 0 -0.01" material="grey"/>
    <body name="box" pos="{' '.join(map(str, BOX_POS))}" euler="0 0 0.3">
      <geom name="box" type="box" size="{' '.join(map(str, BOX_HALF))}" rgba="0.9 0.1 0.1 1"/>
    </body>
    <geom name="ball" type="sphere" size="{SPHERE_R}" pos="{' '.join(map(str, SPHERE_POS))}" rgba="0.1 0.2 0.9 1" group="1"/>
    <camera name="front" pos="{' '.join(map(str, CAM.pos))}" xyaxes="{xy}" fovy="{CAM.fovy}"/>
  </worldbody>
</mujoco>"""


@pytest.fixture(scope="module")
def shot():
    m = mujoco.MjModel.from_xml_string(_xml())
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    mx = mjx.put_model(m)
    dx = mjx.put_data(m, d)
    rgb, depth, points, gid = jax.jit(lambda dx: camera.render(mx, dx, CAM, 0))(dx)
    extr = camera.extrinsics(dx, 0)
    return dict(m=m, d=d, mx=mx, dx=dx, rgb=np.asarray(rgb), depth=np.asarray(depth), points=np.asarray(points),
                gid=np.asarray(gid), k=camera.intrinsics(CAM), extr=np.asarray(extr))


def test_extrinsics_follow_opencv_convention(shot):
    k, extr = shot["k"], shot["extr"]
    np.testing.assert_allclose(extr[:3, :3] @ extr[:3, :3].T, np.eye(3), atol=1e-6)
    cam_pos = -extr[:3, :3].T @ extr[:3, 3]
    np.testing.assert_allclose(cam_pos, CAM.pos, atol=1e-6)
    # The look-at point lies on the optical axis (+z, in front) and projects to the image centre.
    p = extr[:3, :3] @ np.asarray(CAM.lookat) + extr[:3, 3]
    assert p[2] > 0
    uv = (k @ p)[:2] / p[2]
    np.testing.assert_allclose(uv, [CAM.width / 2, CAM.height / 2], atol=1e-4)
    # World up projects upwards in the image (smaller row v).
    q = extr[:3, :3] @ (np.asarray(CAM.lookat) + [0, 0, 0.1]) + extr[:3, 3]
    assert (k @ q)[1] / q[2] < CAM.height / 2
    f = 0.5 * CAM.height / np.tan(np.deg2rad(CAM.fovy) / 2)
    np.testing.assert_allclose(k, [[f, 0, 32], [0, f, 24], [0, 0, 1]], atol=1e-5)


def _box_sdf(p):
    m = mujoco.MjModel.from_xml_string(_xml())
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    g = m.geom("box").id
    local = (p - d.geom_xpos[g]) @ d.geom_xmat[g].reshape(3, 3)
    q = np.abs(local) - BOX_HALF
    return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)


def test_unprojected_depth_lies_on_surfaces_and_reprojects(shot):
    m, depth, gid, k, extr = shot["m"], shot["depth"], shot["gid"], shot["k"], shot["extr"]
    pts, valid = unproject_depth(jnp.asarray(depth)[None], jnp.asarray(k)[None], jnp.asarray(extr)[None])
    pts, valid = np.asarray(pts[0]), np.asarray(valid[0])
    on_box = gid == m.geom("box").id
    on_ball = gid == m.geom("ball").id
    assert on_box.sum() > 50 and on_ball.sum() > 20
    np.testing.assert_array_equal(valid, gid >= 0)
    assert np.abs(_box_sdf(pts[on_box])).max() < 0.01
    ball_err = np.abs(np.linalg.norm(pts[on_ball] - SPHERE_POS, axis=-1) - SPHERE_R)
    assert ball_err.max() < 0.01
    # The renderer's own hit points agree with the unprojection.
    np.testing.assert_allclose(pts[valid], shot["points"][valid], atol=2e-3)
    # Each 3D point projects back to the centre of the pixel it came from.
    rows, cols = np.nonzero(on_box)
    cam = pts[rows, cols] @ extr[:3, :3].T + extr[:3, 3]
    uv = cam @ k.T
    uv = uv[:, :2] / uv[:, 2:]
    np.testing.assert_allclose(uv, np.stack([cols + 0.5, rows + 0.5], -1), atol=0.02)


def test_depth_matches_c_mj_ray(shot):
    """Independent of our camera maths: C mj_ray along MuJoCo's own camera frame and fovy."""
    m, d, depth = shot["m"], shot["d"], shot["depth"]
    cam_mat = d.cam_xmat[0].reshape(3, 3)
    f = 0.5 * CAM.height / np.tan(np.deg2rad(m.cam_fovy[0]) / 2)
    geomid = np.zeros(1, np.int32)
    for r, c in [(0, 0), (24, 32), (30, 10), (40, 60), (10, 50)]:
        x = (c + 0.5 - CAM.width / 2) / f
        y = (r + 0.5 - CAM.height / 2) / f
        local = np.array([x, -y, -1.0])  # MuJoCo camera: looks along -z, +y up
        vec = cam_mat @ local
        dist = mujoco.mj_ray(m, d, d.cam_xpos[0], vec / np.linalg.norm(vec), None, 1, -1, geomid)
        want = dist * np.linalg.norm([x, y, 1.0]) ** -1 if dist >= 0 else 0.0
        np.testing.assert_allclose(depth[r, c], want, atol=1e-4, err_msg=f"pixel {(r, c)}")
        assert shot["gid"][r, c] == (geomid[0] if dist >= 0 else -1)


def test_shading_and_colours(shot):
    m, rgb, gid = shot["m"], shot["rgb"], shot["gid"]
    assert rgb.min() >= 0 and rgb.max() <= 1
    ball = rgb[gid == m.geom("ball").id]
    box = rgb[gid == m.geom("box").id]
    # Hue of each geom is its rgba scaled by a Lambert factor in [ambient, 1].
    for px, rgba in ((ball, np.array([0.1, 0.2, 0.9])), (box, np.array([0.9, 0.1, 0.1]))):
        factor = px / rgba
        np.testing.assert_allclose(factor, factor[:, :1].repeat(3, 1), atol=1e-5)
        assert factor.min() >= camera.AMBIENT - 1e-5 and factor.max() <= 1 + 1e-5
    # A sphere shows a range of shading; the floor (material colour) is grey.
    assert np.ptp(ball[:, 2]) > 0.2
    floor = rgb[gid == m.geom("floor").id]
    np.testing.assert_allclose(floor[:, 0], floor[:, 1], atol=1e-5)
    np.testing.assert_allclose(rgb[gid < 0], np.broadcast_to(camera.BACKGROUND, rgb[gid < 0].shape), atol=1e-6)


def test_point_cloud_crop_and_fps(shot):
    ws = camera.Workspace(low=(-0.5, -0.5, 0.001), high=(0.5, 0.5, 0.5))  # drops the floor's top
    cloud, n_valid = camera.point_cloud(jnp.asarray(shot["points"]), jnp.asarray(shot["gid"]), 256, ws)
    cloud = np.asarray(cloud)
    assert cloud.shape == (256, 3)
    m = shot["m"]
    objects = np.isin(shot["gid"], [m.geom("box").id, m.geom("ball").id]) & (shot["points"][..., 2] >= 0.001)
    assert int(n_valid) == objects.sum()  # every object pixel above the floor, nothing of the floor
    assert np.all(cloud[:, 2] >= 0.001)
    # FPS spreads out: the sampled set covers both objects.
    assert (np.linalg.norm(cloud - SPHERE_POS, axis=-1) < SPHERE_R + 0.01).sum() > 10
    assert (np.abs(_box_sdf(cloud)) < 0.01).sum() > 10
    # Fewer valid points than requested: the sample repeats points, all of them valid.
    few = np.zeros((4, 4), np.int32) - 1
    few[0, :3] = 0
    pts = jnp.arange(48, dtype=jnp.float32).reshape(4, 4, 3) * 0.01
    small, nv = camera.point_cloud(pts, jnp.asarray(few), 8, ws)
    assert int(nv) == 3
    assert {tuple(p) for p in np.asarray(small).round(4)} <= {tuple(p) for p in np.asarray(pts[0, :3]).round(4)}


def test_refined_cloud_samples_objects_densely(shot):
    """camera_point_cloud: 2 x 2 rays over every kept pixel and its neighbours, group 1 dropped."""
    m, mx, dx = shot["m"], shot["mx"], shot["dx"]
    box, ball = m.geom("box").id, m.geom("ball").id
    ws = camera.Workspace(low=(-0.5, -0.5, 0.001), high=(0.5, 0.5, 0.5), drop_groups=(), supersample=2)
    kept_px = (np.isin(shot["gid"], [box, ball]) & (shot["points"][..., 2] >= 0.001)).sum()
    cloud, nv = jax.jit(lambda dx: camera.camera_point_cloud(mx, dx, CAM, 0, 512, ws))(dx)
    cloud, nv = np.asarray(cloud), int(nv)
    # About 4 hits per kept pixel (edge pixels lose some sub-rays, their neighbours add some).
    assert 3.5 * kept_px < nv < 4.5 * kept_px, (nv, kept_px)
    on_ball = np.abs(np.linalg.norm(cloud - SPHERE_POS, axis=-1) - SPHERE_R) < 1e-3
    on_box = np.abs(_box_sdf(cloud)) < 1e-3
    assert np.all(on_ball | on_box) and on_ball.sum() > 50 and on_box.sum() > 100
    # Dropping group 1 (the ball) leaves the box alone; the ball still occludes what is behind it.
    ws_drop = camera.Workspace(low=ws.low, high=ws.high, drop_groups=(1,), supersample=2)
    np.testing.assert_array_equal(camera.kept_geoms(mx, ws_drop), np.asarray(m.geom_group) != 1)
    cloud2, nv2 = jax.jit(lambda dx: camera.camera_point_cloud(mx, dx, CAM, 0, 512, ws_drop))(dx)
    cloud2 = np.asarray(cloud2)
    assert np.all(np.abs(_box_sdf(cloud2)) < 1e-3) and 0 < int(nv2) < nv
    # supersample 1: the image's own kept hits.
    ws1 = camera.Workspace(low=ws.low, high=ws.high, drop_groups=(), supersample=1)
    _, nv1 = camera.camera_point_cloud(mx, dx, CAM, 0, 512, ws1, jnp.asarray(shot["points"]), jnp.asarray(shot["gid"]))
    assert int(nv1) == kept_px


def test_refine_hits_go_through_sub_pixel_centres(shot):
    mx, dx, k, extr = shot["mx"], shot["dx"], shot["k"], shot["extr"]
    rows, cols = np.nonzero(shot["gid"] == shot["m"].geom("box").id)
    pick = np.arange(0, len(rows), max(1, len(rows) // 20))
    pixel = jnp.asarray(rows[pick] * CAM.width + cols[pick], jnp.int32)
    used = jnp.arange(len(pick)) < len(pick) - 1  # the last slot unused
    pts, gid = camera.refine_hits(mx, dx, CAM, 0, pixel, used, 2)
    pts, gid = np.asarray(pts).reshape(len(pick), 4, 3), np.asarray(gid).reshape(len(pick), 4)
    assert np.all(gid[-1] == -1) and np.all(gid[:-1] >= 0)
    cam = pts[:-1] @ extr[:3, :3].T + extr[:3, 3]
    uv = cam @ k.T
    uv = uv[..., :2] / uv[..., 2:]
    want = np.stack([cols[pick][:-1, None] + np.array([0.25, 0.75, 0.25, 0.75]),
                     rows[pick][:-1, None] + np.array([0.25, 0.25, 0.75, 0.75])], -1)
    np.testing.assert_allclose(uv, want, atol=0.02)


def test_point_cloud_overflow_keeps_a_spread_subset():
    """More hits than max_candidates: FPS runs on a pseudo-random subset, num_valid counts all."""
    rng = np.random.default_rng(0)
    pts = jnp.asarray(rng.uniform(-0.1, 0.1, (64, 64, 3)).astype(np.float32) + np.array([0, 0, 0.2], np.float32))
    gid = jnp.zeros((64, 64), jnp.int32).at[:32].set(-1)  # top half misses: 2048 valid in the bottom rows
    ws = camera.Workspace(low=(-1, -1, 0), high=(1, 1, 1), max_candidates=1024)
    cloud, nv = camera.point_cloud(pts, gid, 256, ws)
    assert int(nv) == 2048
    cloud = np.asarray(cloud)
    flat = np.asarray(pts).reshape(-1, 3)
    idx = [int(np.nonzero(np.all(flat == c, -1))[0][0]) for c in cloud]
    assert len(set(idx)) == 256 and min(idx) >= 32 * 64  # distinct valid points only
    rows = np.asarray(idx) // 64
    assert rows.min() < 36 and rows.max() > 60  # drawn from all over the valid rows, not the first ones
