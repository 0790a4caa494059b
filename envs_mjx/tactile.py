"""Touch from MJX contact forces: `force6d`, `marker2d`, `vt_image`, the contact label.

All functions are pure JAX and work on any MJX model/data; pad geoms are given as a static tuple.

Conventions
- Contact forces come from the constraint solver (`mujoco.mjx._src.support.contact_force_dim`,
  vectorised over all contacts of each condim). For each pad we sum over the contacts that involve
  it the force *the rest of the world applies on the pad*, rotated into the pad geom's frame.
- `force6d[p] = [normal (3), tangential (3)]`: the component along the contact normal and the rest.
  In our grippers the pad frame's +z points into the finger, so a load pressing on the pad gives
  a normal vector ~ (0, 0, +F).
- `marker2d` (FOTS-style Gaussian superposition): markers on a 7 x 9 grid over the pad face
  (x across, y along the finger). A contact at pad-plane point c with normal load N and in-plane
  tangential load (tx, ty) displaces marker m by
      u(m) = g(m) * [ K_DILATE * N * (m - c) / SIGMA  +  K_SHEAR * (tx, ty) ],
      g(m) = exp(-|m - c|^2 / (2 SIGMA^2)),
  summed over contacts (mm; SIGMA = 4 mm, K_DILATE = 0.08 mm/N, K_SHEAR = 0.1 mm/N).
  Normal load dilates the markers around the contact, tangential load shifts them.
- `vt_image`: a 16 x 16 image of the pad face; each contact is splatted with the same Gaussian:
  R = clip(K_PRESS * sum N g), G / B = 0.5 + clip(K_IMG_SHEAR * sum t_{x/y} g, +-0.5).
  Without contact the image is (0, 0.5, 0.5) everywhere.
- Contact label: 1 when the normal force magnitude on any pad of the acting gripper exceeds
  `CONTACT_THRESHOLD` = 0.5 N.
- Sensor options (`SensorConfig`, all off by default): Gaussian noise (N, relative to force),
  saturation (clip |force| per pad), dropout (a pad reads zero with a probability per frame).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from mujoco.mjx._src import support

CONTACT_THRESHOLD = 0.5  # N, on any pad of the acting gripper
MARKER_GRID = (7, 9)  # across x, along y
SIGMA = 0.004  # m, Gaussian elastic kernel width
K_DILATE = 0.08  # mm of radial marker motion per N of normal load (at |m - c| = SIGMA)
K_SHEAR = 0.1  # mm of marker shift per N of tangential load
K_PRESS = 0.08  # vt_image red per N (kernel-weighted)
K_IMG_SHEAR = 0.05  # vt_image green/blue per N
VT_SIZE = (16, 16)


@dataclasses.dataclass(frozen=True, kw_only=True)
class SensorConfig:
  """Sensor-model options; the default is an ideal sensor."""

  noise_std: float = 0.0  # N, additive Gaussian on force6d (marker2d/vt_image follow from it)
  saturation: float = 0.0  # N, clip each pad's |normal| and |tangential| (0 = off)
  dropout: float = 0.0  # probability that a pad reads zero in a frame

  def __post_init__(self):
    allowed = {"noise_std": (0.0, math.inf, "a finite number >= 0 (N)"),
               "saturation": (0.0, math.inf, "a finite number >= 0 (N; 0 = off)"),
               "dropout": (0.0, 1.0, "a probability in [0, 1]")}
    for name, (lo, hi, text) in allowed.items():
      value = getattr(self, name)
      if (isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value)
          or not lo <= value <= hi):
        raise ValueError(f"SensorConfig.{name}={value!r}: expected {text}")


def _contacts(m, d):
  """All solver contacts: (force on geom2 in world [C, 3], normal [C, 3], pos [C, 3], g1, g2)."""
  c = d._impl.contact
  forces, idxs = [], []
  for dim in sorted(set(np.asarray(c.dim).tolist())):
    f, idx = support.contact_force_dim(m, d, dim)
    forces.append(f)
    idxs.append(idx)
  if not idxs:
    z = jnp.zeros((0, 3))
    return z, z, z, jnp.zeros((0,), jnp.int32), jnp.zeros((0,), jnp.int32)
  idx = np.concatenate(idxs)
  f = jnp.concatenate(forces)[:, :3]  # [C, 3] in contact frame: normal, tangent1, tangent2
  frame = c.frame[idx]  # [C, 3, 3], rows: normal, t1, t2
  f_world = jnp.einsum("ci,cij->cj", f, frame)
  return f_world, frame[:, 0], c.pos[idx], c.geom1[idx], c.geom2[idx]


def pad_contacts(m, d, pad_geom_ids: Sequence[int]):
  """Per pad, per contact: weight/sign, normal and tangential force and point in the pad frame.

  Returns (fn [P, C, 3], ft [P, C, 3], xy [P, C, 2]) with zeros for contacts not on that pad.
  """
  f_world, normal, pos, g1, g2 = _contacts(m, d)
  pads = jnp.asarray(pad_geom_ids, jnp.int32)
  # Force on the pad: +f if the pad is geom2, -f if it is geom1, 0 if not involved.
  sign = (g2[None] == pads[:, None]).astype(f_world.dtype) - (g1[None] == pads[:, None]).astype(f_world.dtype)
  f_pad = sign[..., None] * f_world[None]  # [P, C, 3]
  fn_w = jnp.sum(f_pad * normal[None], -1, keepdims=True) * normal[None]
  ft_w = f_pad - fn_w
  rot = d.geom_xmat[pads]  # [P, 3, 3], columns are the pad axes in world
  to_pad = lambda v: jnp.einsum("pcj,pjk->pck", v, rot)
  rel = pos[None] - d.geom_xpos[pads][:, None]
  return to_pad(fn_w), to_pad(ft_w), to_pad(rel)[..., :2]


def force6d(m, d, pad_geom_ids: Sequence[int]) -> jax.Array:
  """[P, 6] per pad: summed normal force vector and tangential force vector, pad frame, N."""
  fn, ft, _ = pad_contacts(m, d, pad_geom_ids)
  return jnp.concatenate([fn.sum(1), ft.sum(1)], -1)


def pair_force(m, d, geoms_a: Sequence[int], geoms_b: Sequence[int]) -> jax.Array:
  """World-frame force [3] that geoms_b apply on geoms_a, summed over their contacts."""
  f_world, _, _, g1, g2 = _contacts(m, d)
  a = jnp.asarray(geoms_a, jnp.int32)
  b = jnp.asarray(geoms_b, jnp.int32)
  in_a1 = (g1[:, None] == a[None]).any(1)
  in_a2 = (g2[:, None] == a[None]).any(1)
  in_b1 = (g1[:, None] == b[None]).any(1)
  in_b2 = (g2[:, None] == b[None]).any(1)
  sign = (in_a2 & in_b1).astype(f_world.dtype) - (in_a1 & in_b2).astype(f_world.dtype)
  return jnp.sum(sign[:, None] * f_world, 0)


def _marker_grid(pad_half_xy) -> np.ndarray:
  """[63, 2] marker rest positions in the pad plane (m)."""
  hx, hy = pad_half_xy
  nx, ny = MARKER_GRID
  gx, gy = np.meshgrid(np.linspace(-hx, hx, nx) * 0.85, np.linspace(-hy, hy, ny) * 0.85, indexing="xy")
  return np.stack([gx.ravel(), gy.ravel()], -1).astype(np.float32)


def _kernel(points, xy):
  """[P, N, C] Gaussian weights between N sample points and C contact points per pad."""
  diff = points[None, :, None, :] - xy[:, None, :, :]  # [P, N, C, 2]
  return diff, jnp.exp(-jnp.sum(diff**2, -1) / (2 * SIGMA**2))


def marker2d_from(fn, ft, xy, pad_half_xy) -> jax.Array:
  """[P, 63, 2] marker displacements (mm) from per-contact pad-frame loads."""
  pts = jnp.asarray(_marker_grid(pad_half_xy))
  diff, g = _kernel(pts, xy)
  n = jnp.abs(fn[..., 2])  # [P, C]
  dilate = K_DILATE * jnp.einsum("pmc,pc,pmcj->pmj", g, n, diff) / SIGMA
  shear = K_SHEAR * jnp.einsum("pmc,pcj->pmj", g, ft[..., :2])
  return dilate + shear


def vt_image_from(fn, ft, xy, pad_half_xy, size=VT_SIZE) -> jax.Array:
  """[P, H, W, 3] visuo-tactile image in [0, 1] from per-contact pad-frame loads."""
  hx, hy = pad_half_xy
  h, w = size
  gy, gx = np.meshgrid(np.linspace(-hy, hy, h), np.linspace(-hx, hx, w), indexing="ij")
  pts = jnp.asarray(np.stack([gx.ravel(), gy.ravel()], -1).astype(np.float32))
  _, g = _kernel(pts, xy)  # [P, HW, C]
  n = jnp.abs(fn[..., 2])
  r = jnp.clip(K_PRESS * jnp.einsum("pmc,pc->pm", g, n), 0.0, 1.0)
  gb = 0.5 + jnp.clip(K_IMG_SHEAR * jnp.einsum("pmc,pcj->pmj", g, ft[..., :2]), -0.5, 0.5)
  img = jnp.concatenate([r[..., None], gb], -1)
  return img.reshape(fn.shape[0], h, w, 3)


def apply_sensor_model(key, fn, ft, cfg: SensorConfig):
  """Noise, saturation and dropout on per-contact pad loads (identity with the default config)."""
  if cfg.noise_std > 0:
    k1, k2, key = jax.random.split(key, 3)
    # Noise is added to the summed reading and spread over the contacts in proportion to load.
    fn = fn + cfg.noise_std * jax.random.normal(k1, fn.shape) * (jnp.abs(fn) > 0)
    ft = ft + cfg.noise_std * jax.random.normal(k2, ft.shape) * (jnp.abs(ft) > 0)
  if cfg.saturation > 0:
    def sat(v):
      tot = jnp.linalg.norm(v.sum(1), axis=-1, keepdims=True)  # [P, 1]
      scale = jnp.minimum(1.0, cfg.saturation / jnp.maximum(tot, 1e-9))
      return v * scale[:, None]
    fn, ft = sat(fn), sat(ft)
  if cfg.dropout > 0:
    keep = jax.random.bernoulli(key, 1.0 - cfg.dropout, (fn.shape[0], 1, 1)).astype(fn.dtype)
    fn, ft = fn * keep, ft * keep
  return fn, ft


def read(key, m, d, pad_geom_ids: Sequence[int], pad_half_xy, cfg: SensorConfig = SensorConfig()):
  """All three tactile formats from one set of contacts: {"force6d", "marker2d", "vt_image"}."""
  fn, ft, xy = pad_contacts(m, d, pad_geom_ids)
  fn, ft = apply_sensor_model(key, fn, ft, cfg)
  return {
      "force6d": jnp.concatenate([fn.sum(1), ft.sum(1)], -1),
      "marker2d": marker2d_from(fn, ft, xy, pad_half_xy),
      "vt_image": vt_image_from(fn, ft, xy, pad_half_xy),
  }


def contact_label(force6d_pads: jax.Array, pad_mask) -> jax.Array:
  """1.0 when any pad selected by `pad_mask` [P] has |normal force| > CONTACT_THRESHOLD."""
  fn = jnp.linalg.norm(force6d_pads[:, :3], axis=-1)
  return jnp.any((fn > CONTACT_THRESHOLD) & jnp.asarray(pad_mask, bool)).astype(jnp.float32)
