"""RGB (and optional depth) images by vmapping `mjx.ray` over pixel rays.

Flat geom colour with simple shading: Lambert against one fixed directional light plus ambient,
with the surface normal computed analytically at the hit point for planes, spheres, capsules,
ellipsoids and boxes (other types shade as if facing the camera). Pixels that hit nothing get
the background colour. Cameras are MJCF `<camera>`s, so MJX kinematics moves the wrist cameras;
`render_poses` takes camera poses directly (`look_at`), for a view that is not in the model (third_person.py).
Cost grows with (pixels x geoms in the ray groups): keep scenes small; measured ~0.25 ms per
32 x 32 image per env on CPU.
"""
from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

LIGHT_DIR = np.array([0.3, -0.4, -1.0]) / np.linalg.norm([0.3, -0.4, -1.0])
AMBIENT = 0.35
BACKGROUND = np.array([0.55, 0.65, 0.8], np.float32)
RENDER_GROUPS = (1, 1, 1, 0, 0, 0)  # geom groups 0-2 are visible, 3-5 hidden from cameras


def pixel_dirs(fovy_deg: float, h: int, w: int) -> np.ndarray:
  """[H * W, 3] unit ray directions in the camera frame (looking along -z, y up), row-major."""
  t = np.tan(np.deg2rad(fovy_deg) / 2)
  ys = (1 - 2 * (np.arange(h) + 0.5) / h) * t
  xs = (2 * (np.arange(w) + 0.5) / w - 1) * t * w / h
  gx, gy = np.meshgrid(xs, ys)
  v = np.stack([gx, gy, -np.ones_like(gx)], -1).reshape(-1, 3)
  return (v / np.linalg.norm(v, axis=-1, keepdims=True)).astype(np.float32)


def _normal(m, d, gid, p):
  """World-frame surface normal of geom `gid` at world point `p`."""
  gid = jnp.maximum(gid, 0)
  rot = d.geom_xmat[gid]
  q = rot.T @ (p - d.geom_xpos[gid])  # point in the geom frame
  size = m.geom_size[gid]
  gtype = jnp.asarray(m.geom_type)[gid]
  n_plane = jnp.array([0.0, 0.0, 1.0])
  n_sphere = q
  n_capsule = q - jnp.array([0.0, 0.0, jnp.clip(q[2], -size[1], size[1])])
  n_ellipsoid = q / jnp.maximum(size, 1e-6) ** 2
  ratio = jnp.abs(q) / jnp.maximum(size, 1e-6)
  n_box = jax.nn.one_hot(jnp.argmax(ratio), 3) * jnp.sign(q)
  n = jnp.select(
      [gtype == mujoco.mjtGeom.mjGEOM_PLANE, gtype == mujoco.mjtGeom.mjGEOM_SPHERE,
       gtype == mujoco.mjtGeom.mjGEOM_CAPSULE, gtype == mujoco.mjtGeom.mjGEOM_ELLIPSOID,
       gtype == mujoco.mjtGeom.mjGEOM_BOX],
      [n_plane, n_sphere, n_capsule, n_ellipsoid, n_box], jnp.zeros(3))
  n = rot @ n
  return n / jnp.maximum(jnp.linalg.norm(n), 1e-9)


def look_at(pos, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
  """[3, 3] camera-to-world rotation (columns: the camera's x, y, z axes; it looks along its -z) of a camera at
  `pos` looking at `target`: what MJX keeps in `cam_xmat`, for a camera that is not in the model."""
  f = np.asarray(target, float) - np.asarray(pos, float)
  f /= np.linalg.norm(f)
  x = np.cross(f, up)
  x /= np.linalg.norm(x)
  return np.stack([x, np.cross(x, f), -f], 1).astype(np.float32)


def render(m, d, cam_ids: Sequence[int], geom_rgb: jax.Array, dirs: np.ndarray, h: int, w: int,
           depth: bool = False, bodyexclude: Sequence[int] | int = -1):
  """[C, H, W, 3] RGB in [0, 1] (and [C, H, W] depth, metres along the ray, if `depth`).

  cam_ids: static camera ids; dirs [C, H * W, 3]: `pixel_dirs(...)` of each camera (static).
  `geom_rgb` [ngeom, 3] holds per-geom colours (per env, so colours can be randomized).
  All cameras' rays go through one vmap, so the ray caster is compiled once.
  """
  ids = np.asarray(cam_ids)
  return render_poses(m, d, d.cam_xpos[ids], d.cam_xmat[ids], geom_rgb, dirs, h, w, depth, bodyexclude)


def render_poses(m, d, pos, xmat, geom_rgb: jax.Array, dirs: np.ndarray, h: int, w: int,
                 depth: bool = False, bodyexclude: Sequence[int] | int = -1):
  """`render` from C camera poses given directly: `pos` [C, 3] world positions, `xmat` [C, 3, 3] camera-to-world
  rotations (`look_at`), e.g. a third-person view that is not a camera of the model."""
  n_cam = pos.shape[0]
  origins = jnp.repeat(jnp.asarray(pos), h * w, axis=0)  # [C * N, 3]
  world_dirs = jnp.einsum("cnj,ckj->cnk", jnp.asarray(dirs), jnp.asarray(xmat)).reshape(-1, 3)

  def one(origin, v):
    dist, gid = mjx.ray(m, d, origin, v, geomgroup=RENDER_GROUPS, bodyexclude=bodyexclude)
    hit = gid >= 0
    p = origin + dist * v
    n = _normal(m, d, gid, p)
    n = jnp.where(jnp.dot(n, v) > 0, -n, n)  # face the camera
    shade = AMBIENT + (1 - AMBIENT) * jnp.maximum(0.0, -jnp.dot(n, LIGHT_DIR))
    rgb = jnp.where(hit, geom_rgb[jnp.maximum(gid, 0)] * shade, BACKGROUND)
    return rgb, jnp.where(hit, dist, 0.0)

  rgb, dist = jax.vmap(one)(origins, world_dirs)
  rgb = jnp.clip(rgb, 0.0, 1.0).reshape(n_cam, h, w, 3)
  if depth:
    return rgb, dist.reshape(n_cam, h, w)
  return rgb
