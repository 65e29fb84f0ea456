"""Ray-cast RGB-D camera and point cloud in pure JAX (``vmap(mjx.ray)`` over pixels).

Conventions (those of ``mla_jax.types``):

* ``intrinsics`` f32[3, 3] is the OpenCV pinhole matrix ``[[f, 0, cx], [0, f, cy], [0, 0, 1]]``
  with ``f = 0.5 H / tan(fovy / 2)`` (MuJoCo's ``fovy`` is vertical) and the principal point at
  the image centre ``cx = W / 2, cy = H / 2``. Pixel (row r, column c) covers
  ``[c, c + 1) x [r, r + 1)`` and is sampled by one ray through its centre
  ``K^-1 [c + 0.5, r + 0.5, 1]``, the convention of ``mla_jax.geometry.unproject_depth``.
* ``extrinsics`` f32[4, 4] maps world to the OpenCV camera frame (x right, y down, z forward).
  MuJoCo cameras look along their -z with +y up, so ``R_cv = diag(1, -1, -1) cam_xmat^T``.
* ``depth`` is z-depth along the optical axis in metres, 0 where the ray hits nothing.
* ``rgb`` is float in [0, 1]: the hit geom's colour (its material's colour if it has one) with
  Lambert shading from a fixed directional light, using analytic surface normals of the
  primitive that was hit; misses get a constant background colour.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from mla_jax.geometry import farthest_point_sample
from mla_jax.sim.scene import CameraSpec

LIGHT_DIR = np.array([0.4, 0.3, 1.0]) / np.linalg.norm([0.4, 0.3, 1.0])  # towards the light
AMBIENT = 0.35
BACKGROUND = (0.78, 0.82, 0.88)
_CV_FROM_MJ = np.diag([1.0, -1.0, -1.0])

# MuJoCo geom type codes (mjtGeom).
_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _BOX = 0, 2, 3, 4, 6


@dataclasses.dataclass(frozen=True)
class Workspace:
    """What the point cloud keeps, and how densely it samples it.

    Crop: hits inside the axis-aligned world box ``[low, high]`` on geoms whose group is not in
    ``drop_groups``. The default box is the work area above the table top: from 1 mm over the
    table (whose own hits lie at z = 0 to float precision; the thinnest object,
    ``press_stamp``'s paper, stands 2 mm tall) to 0.35 m (lifted objects reach 0.22 m; the
    gripper is kept while it holds or approaches them, not at home 0.5 m up), over x in
    [0.2, 0.8], y in [-0.4, 0.4] (every task's objects and, in ``bimanual_lift``, both grippers).
    Group 1 holds the arm's link visuals (``mla_jax.sim.scene``), which are dropped: they still
    occlude what lies behind them, but the cloud keeps the objects and the gripper (hand,
    fingers, pads), not the table or the arm.

    Density: the objects cover a few dozen pixels of the 64 x 64 image, so every pixel whose
    hit is kept, or that neighbours one (3 x 3), is ray-cast again with ``supersample`` x
    ``supersample`` rays spread over it (the density of a ``supersample`` times finer image there,
    without casting the rest of the image again), at most ``max_refined_pixels`` of them (the
    kept pixels first, then their neighbours, each set in a fixed pseudo-random order if it
    overflows). ``supersample = 1`` uses the image's own hits. ``max_candidates`` bounds what
    farthest point sampling scans (a fixed pseudo-random subset of the kept points beyond it).
    """

    low: Sequence[float] = (0.2, -0.4, 0.001)
    high: Sequence[float] = (0.8, 0.4, 0.35)
    drop_groups: Tuple[int, ...] = (1,)
    supersample: int = 2
    max_refined_pixels: int = 1024
    max_candidates: int = 2048


def intrinsics(cam: CameraSpec) -> np.ndarray:
    """OpenCV intrinsics of the camera at its render resolution. -> f32[3, 3]"""
    f = 0.5 * cam.height / math.tan(math.radians(cam.fovy) / 2.0)
    return np.array([[f, 0.0, cam.width / 2.0], [0.0, f, cam.height / 2.0], [0.0, 0.0, 1.0]], np.float32)


def extrinsics(d: mjx.Data, cam_id: int) -> jax.Array:
    """World -> OpenCV camera transform of MuJoCo camera ``cam_id``. -> f32[4, 4]"""
    rot = jnp.asarray(_CV_FROM_MJ, jnp.float32) @ d.cam_xmat[cam_id].reshape(3, 3).T
    trans = -rot @ d.cam_xpos[cam_id]
    top = jnp.concatenate([rot, trans[:, None]], 1)
    return jnp.concatenate([top, jnp.array([[0.0, 0.0, 0.0, 1.0]], jnp.float32)], 0)


def _pixel_rays_cv(cam: CameraSpec) -> np.ndarray:
    """Unnormalised OpenCV-frame ray per pixel, z = 1. -> f32[H, W, 3]"""
    k = intrinsics(cam)
    v, u = np.meshgrid(np.arange(cam.height) + 0.5, np.arange(cam.width) + 0.5, indexing="ij")
    x = (u - k[0, 2]) / k[0, 0]
    y = (v - k[1, 2]) / k[1, 1]
    return np.stack([x, y, np.ones_like(x)], -1).astype(np.float32)


def _surface_normal(m: mjx.Model, d: mjx.Data, gid: jax.Array, point: jax.Array) -> jax.Array:
    """Outward normal of primitive geom ``gid`` at world ``point`` (on its surface). -> f32[3]"""
    rot = d.geom_xmat[gid].reshape(3, 3)
    local = rot.T @ (point - d.geom_xpos[gid])
    size = jnp.asarray(m.geom_size)[gid]
    gtype = jnp.asarray(m.geom_type)[gid]
    sphere = local
    half = size[1]
    capsule = local - jnp.array([0.0, 0.0, jnp.clip(local[2], -half, half)])
    ellipsoid = local / jnp.maximum(size, 1e-9) ** 2
    ratio = jnp.abs(local) / jnp.maximum(size, 1e-9)
    box = jax.nn.one_hot(jnp.argmax(ratio), 3) * jnp.sign(local)
    plane = jnp.array([0.0, 0.0, 1.0])
    n = jnp.where(
        gtype == _BOX,
        box,
        jnp.where(gtype == _CAPSULE, capsule, jnp.where(gtype == _ELLIPSOID, ellipsoid, jnp.where(gtype == _PLANE, plane, sphere))),
    )
    n = rot @ n
    return n / jnp.maximum(jnp.linalg.norm(n), 1e-9)


def _geom_colour(m: mjx.Model, gid: jax.Array) -> jax.Array:
    matid = jnp.asarray(m.geom_matid)[gid]
    geom_rgb = jnp.asarray(m.geom_rgba)[gid, :3]
    mat_rgb = jnp.asarray(m.mat_rgba)[jnp.maximum(matid, 0), :3]
    return jnp.where(matid >= 0, mat_rgb, geom_rgb)


def _cast(m: mjx.Model, d: mjx.Data, cam_id: int, rays_cv: jax.Array) -> tuple:
    """Casts camera ``cam_id``'s rays given in its OpenCV frame (any z > 0 scale), f32[P, 3].

    Returns unit world directions f32[P, 3], hit distances f32[P] (0 on a miss), geom ids
    i32[P] (-1 on a miss) and world hit points f32[P, 3] (the camera position on a miss).
    """
    unit_cv = rays_cv / jnp.linalg.norm(rays_cv, axis=-1, keepdims=True)
    cam_rot = d.cam_xmat[cam_id].reshape(3, 3)
    flat = unit_cv @ (cam_rot @ jnp.asarray(_CV_FROM_MJ, jnp.float32)).T  # f32[P, 3]
    origin = d.cam_xpos[cam_id]
    # Group 0-2 only: sites are not geoms anyway, but tasks may hide helper geoms in group 3+.
    dist, gid = jax.vmap(lambda v: mjx.ray(m, d, origin, v, geomgroup=(1, 1, 1, 0, 0, 0)))(flat)
    hit = dist >= 0.0
    dist = jnp.where(hit, dist, 0.0)
    points = origin + dist[:, None] * flat
    return flat, dist, jnp.where(hit, gid, -1).astype(jnp.int32), points


def render(m: mjx.Model, d: mjx.Data, cam: CameraSpec, cam_id: int) -> tuple:
    """Ray-casts one camera.

    Returns:
      ``rgb f32[H, W, 3]`` in [0, 1], ``depth f32[H, W]`` (z-depth, 0 on a miss),
      ``points f32[H, W, 3]`` world-frame hit points (camera position on a miss) and
      ``geom_id i32[H, W]`` (segmentation: the geom each ray hit, -1 on a miss).
    """
    h, w = cam.height, cam.width
    rays_cv = jnp.asarray(_pixel_rays_cv(cam)).reshape(-1, 3)  # z = 1
    flat, dist, gid, points = _cast(m, d, cam_id, rays_cv)
    hit = gid >= 0
    safe_gid = jnp.maximum(gid, 0)
    normals = jax.vmap(lambda g, p: _surface_normal(m, d, g, p))(safe_gid, points)
    # A ray sees the side of the surface facing it.
    normals = jnp.where(jnp.sum(normals * flat, -1, keepdims=True) > 0, -normals, normals)
    lambert = jnp.clip(normals @ jnp.asarray(LIGHT_DIR, jnp.float32), 0.0, 1.0)
    colour = jax.vmap(lambda g: _geom_colour(m, g))(safe_gid)
    shaded = colour * (AMBIENT + (1.0 - AMBIENT) * lambert[:, None])
    rgb = jnp.where(hit[:, None], shaded, jnp.asarray(BACKGROUND, jnp.float32))
    depth = (dist / jnp.linalg.norm(rays_cv, axis=-1)).reshape(h, w)
    return (
        jnp.clip(rgb, 0.0, 1.0).reshape(h, w, 3),
        depth,
        points.reshape(h, w, 3),
        gid.reshape(h, w),
    )


def _kept(points: jax.Array, geom_id: jax.Array, workspace: Workspace, keep_geom: Optional[np.ndarray]) -> jax.Array:
    """bool[...] hits inside the workspace box on kept geoms. points f32[..., 3], geom_id i32[...]."""
    low, high = jnp.asarray(workspace.low, jnp.float32), jnp.asarray(workspace.high, jnp.float32)
    valid = (geom_id >= 0) & jnp.all((points >= low) & (points <= high), -1)
    if keep_geom is not None:
        valid = valid & jnp.asarray(keep_geom)[jnp.maximum(geom_id, 0)]
    return valid


def kept_geoms(m: mjx.Model, workspace: Workspace) -> Optional[np.ndarray]:
    """bool[ngeom]: geoms whose hits the cloud may keep (None: all)."""
    if not workspace.drop_groups:
        return None
    return ~np.isin(np.asarray(m.geom_group), np.asarray(workspace.drop_groups))


def _first_slots(mask: jax.Array, size: int, order: np.ndarray) -> tuple:
    """Indices of up to ``size`` True entries of flat ``mask``, taken in ``order``; and their count."""
    (slot,) = jnp.nonzero(mask[order], size=size, fill_value=0)
    return jnp.asarray(order)[slot], jnp.minimum(jnp.sum(mask), size)


def point_cloud(
    points: jax.Array,
    geom_id: jax.Array,
    num_points: int = 1024,
    workspace: Workspace = Workspace(),
    keep_geom: Optional[np.ndarray] = None,
) -> tuple:
    """Workspace crop + farthest point sampling of hit points.

    points: f32[..., 3], geom_id: i32[...] (-1 = no hit; same leading shape, e.g. a camera's
    [H, W]), keep_geom: optional bool[ngeom] (see ``kept_geoms``)
    -> ``(cloud f32[num_points, 3], num_valid i32[])``.
    ``num_valid`` counts the kept hits. With fewer of them than ``num_points`` the cloud
    repeats its first point (see ``mla_jax.geometry.farthest_point_sample``); it is all zeros
    when none is kept. With more than ``workspace.max_candidates`` hits, the kept ones are first
    gathered into that many slots (a fixed pseudo-random subset when more are kept), so FPS
    scans that many.
    """
    flat = points.reshape(-1, 3)
    valid = _kept(flat, geom_id.reshape(-1), workspace, keep_geom)
    n_valid = jnp.sum(valid).astype(jnp.int32)
    cap = max(int(workspace.max_candidates), num_points)
    if flat.shape[0] > cap:
        # A fixed shuffle, so an overflow drops kept points uniformly rather than the last ones.
        order = np.random.default_rng(0).permutation(flat.shape[0]).astype(np.int32)
        keep, count = _first_slots(valid, cap, order)
        valid = jnp.arange(cap) < count
        flat = flat[keep]
    idx = farthest_point_sample(flat[None], num_points, valid[None])[0]
    cloud = jnp.where(n_valid > 0, flat[idx], 0.0)
    return cloud.astype(jnp.float32), n_valid


def refine_hits(
    m: mjx.Model, d: mjx.Data, cam: CameraSpec, cam_id: int, pixel: jax.Array, used: jax.Array, factor: int
) -> tuple:
    """Ray-casts ``factor x factor`` rays over each given pixel of camera ``cam_id``.

    pixel: i32[K] flat (row-major) pixel indices at ``cam``'s resolution; used: bool[K] which
    slots are real. Sub-ray ``(i, j)`` of pixel (row r, column c) goes through the image point
    ``(c + (j + 0.5) / factor, r + (i + 0.5) / factor)``.
    -> ``(points f32[K * factor^2, 3], geom_id i32[K * factor^2])``, geom -1 on unused slots.
    """
    w = cam.width
    k = intrinsics(cam)
    off = (np.arange(factor, dtype=np.float32) + 0.5) / factor
    dv, du = np.meshgrid(off, off, indexing="ij")
    u = (pixel % w).astype(jnp.float32)[:, None] + du.reshape(-1)[None]  # f32[K, f^2]
    v = (pixel // w).astype(jnp.float32)[:, None] + dv.reshape(-1)[None]
    rays_cv = jnp.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], jnp.ones_like(u)], -1).reshape(-1, 3)
    _, _, gid, points = _cast(m, d, cam_id, rays_cv)
    gid = jnp.where(jnp.repeat(used, factor * factor), gid, -1)
    return points, gid


def _dilate3(mask: jax.Array) -> jax.Array:
    """3 x 3 binary dilation of bool[H, W]."""
    p = jnp.pad(mask, 1)
    h, w = mask.shape
    out = mask
    for dr in range(3):
        for dc in range(3):
            out = out | p[dr : dr + h, dc : dc + w]
    return out


def camera_point_cloud(
    m: mjx.Model,
    d: mjx.Data,
    cam: CameraSpec,
    cam_id: int,
    num_points: int = 1024,
    workspace: Workspace = Workspace(),
    points: Optional[jax.Array] = None,
    geom_id: Optional[jax.Array] = None,
) -> tuple:
    """The point cloud of camera ``cam_id``: the image's kept hits refined by ``workspace.supersample``.

    ``points``/``geom_id``: the camera's hits from ``render`` (cast here when not given).
    -> ``(cloud f32[num_points, 3], num_valid i32[])``: ``num_valid`` counts the kept hits the
    cloud was sampled from (of the refining rays when ``supersample > 1``).
    """
    if points is None or geom_id is None:
        _, _, points, geom_id = render(m, d, cam, cam_id)
    keep_geom = kept_geoms(m, workspace)
    factor = int(workspace.supersample)
    if factor <= 1:
        return point_cloud(points, geom_id, num_points, workspace, keep_geom)
    kept = _kept(points, geom_id, workspace, keep_geom)  # bool[H, W]
    ring = _dilate3(kept) & ~kept
    # Kept pixels first (all of them unless there are more than the budget), then their neighbours.
    budget = int(workspace.max_refined_pixels)
    order = np.random.default_rng(1).permutation(kept.size).astype(np.int32)
    k_idx, k_count = _first_slots(kept.reshape(-1), budget, order)
    r_idx, r_count = _first_slots(ring.reshape(-1), budget, order)
    slots = jnp.arange(budget)
    pixel = jnp.where(slots < k_count, k_idx, r_idx[jnp.maximum(slots - k_count, 0)])
    pts, gid = refine_hits(m, d, cam, cam_id, pixel, slots < k_count + r_count, factor)
    return point_cloud(pts, gid, num_points, workspace, keep_geom)
