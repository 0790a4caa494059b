"""A third-person view of recorded episodes, rendered after the fact from the recorded qpos.

    view = ThirdPerson(env, size=208)                  # backend "auto": MuJoCo's renderer when MUJOCO_GL is set
    frames = view(env.episode_params(reset_key), qpos)  # qpos [T, nq] -> uint8 [T, size, size, 3]

The episode videos (envs_mjx/episode_video.py) show it beside the three camera views. The rollouts record qpos
(the scripted oracle's and `train.evaluate.make_rollout(record=True)`), and an episode's parameters (layout,
colours: what `spec.apply` writes into the model) come back from its reset key (`Env.episode_params`), so only
the N video episodes are rendered, once, at any size, and the eval's compiled rollout is unchanged.

Backends:
- `raycast`: our ray caster (envs_mjx/camera.py, `mjx.ray` per pixel; flat colours, one light, no shadows) from a
  fixed camera that is not in the model, jitted over the frames. Works on any machine.
- `mujoco`: MuJoCo's OpenGL renderer (`mujoco.Renderer`; shadows, the scene's light) from the same pose, for a
  machine with GL (`MUJOCO_GL=egl` headless, `osmesa`, or a display with `glfw`).
- `auto` (default): `mujoco` when MUJOCO_GL names egl / osmesa / glfw and a renderer can be made, else `raycast`.
"""
from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from envs_mjx import camera as camera_lib

EYE = (0.36, -0.56, 0.66)  # the camera, metres (world frame): in front of the table, on the right arm's side, above
TARGET = (0.0, 0.08, 0.06)  # what it looks at: the middle of the workspace, just above the table
FOVY = 50.0  # vertical field of view, degrees
BACKENDS = ("auto", "raycast", "mujoco")
GL_BACKENDS = ("egl", "osmesa", "glfw")


def _uint8(rgb) -> np.ndarray:
  return np.clip(np.nan_to_num(np.asarray(rgb) * 255.0 + 0.5), 0, 255).astype(np.uint8)  # NaN (a blown-up sim): 0


class ThirdPerson:
  """`view(params, qpos [T, nq]) -> uint8 [T, size, size, 3]` of one env's episodes (see the module doc)."""

  def __init__(self, env, size: int = 208, backend: str = "auto", frames_per_call: int = 8):
    if backend not in BACKENDS:
      raise ValueError(f"backend={backend!r}: expected one of {', '.join(BACKENDS)}")
    if not isinstance(size, (int, np.integer)) or size < 8:
      raise ValueError(f"size={size!r}: expected an integer >= 8 (pixels per side)")
    self.env, self.size = env, int(size)
    if backend == "auto":
      backend = "mujoco" if os.environ.get("MUJOCO_GL", "").lower() in GL_BACKENDS and _gl_works(env) else "raycast"
    self.backend = backend
    self._renderer = None
    if backend == "raycast":
      self._render = jax.jit(self._raycast_fn(frames_per_call))

  @property
  def label(self) -> str:
    return f"third person ({'ray-cast' if self.backend == 'raycast' else 'MuJoCo GL'}, {self.size} px)"

  def __call__(self, params: dict, qpos) -> np.ndarray:
    qpos = np.asarray(qpos, np.float32)
    if qpos.ndim != 2 or qpos.shape[1] != self.env.mj_model.nq:
      raise ValueError(f"qpos: expected [T, {self.env.mj_model.nq}], got {list(qpos.shape)}")
    if self.backend == "raycast":
      return _uint8(self._render(params, qpos))
    return self._mujoco(params, qpos)

  # ---- our ray caster -----------------------------------------------------------------------------------------
  def _raycast_fn(self, frames_per_call: int):
    env, n = self.env, self.size
    dirs = camera_lib.pixel_dirs(FOVY, n, n)[None]
    pos = jnp.asarray(np.asarray(EYE, np.float32))[None]
    xmat = jnp.asarray(camera_lib.look_at(EYE, TARGET))[None]
    d0 = mjx.make_data(env.mx)

    def episode(params, qpos):
      m = env.spec.apply(env.h, env.mx, params)
      rgb = params.get("geom_rgb", jnp.asarray(env.h.base_rgb))

      def frame(q):
        d = mjx.kinematics(m, d0.replace(qpos=q))
        return camera_lib.render_poses(m, d, pos, xmat, rgb, dirs, n, n)[0]

      return jax.lax.map(frame, qpos, batch_size=frames_per_call)

    return episode

  # ---- MuJoCo's renderer ----------------------------------------------------------------------------------------
  def _mujoco(self, params: dict, qpos: np.ndarray) -> np.ndarray:
    import mujoco
    env = self.env
    if self._renderer is None:
      self._model = mujoco.MjModel.from_xml_string(env.xml)
      self._model.vis.global_.fovy = FOVY
      self._model.vis.global_.offwidth = max(self._model.vis.global_.offwidth, self.size)
      self._model.vis.global_.offheight = max(self._model.vis.global_.offheight, self.size)
      self._data = mujoco.MjData(self._model)
      self._renderer = mujoco.Renderer(self._model, self.size, self.size)
    model, data = self._model, self._data
    applied = env.spec.apply(env.h, env.mx, jax.tree.map(jnp.asarray, params))
    for field in ("body_pos", "body_quat", "geom_pos", "geom_quat", "geom_size"):
      getattr(model, field)[:] = np.asarray(getattr(applied, field))
    model.geom_rgba[:, :3] = np.asarray(params.get("geom_rgb", env.h.base_rgb))
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    forward = np.asarray(TARGET) - np.asarray(EYE)
    cam.lookat[:] = TARGET
    cam.distance = float(np.linalg.norm(forward))
    forward /= cam.distance
    cam.azimuth = float(np.degrees(np.arctan2(forward[1], forward[0])))
    cam.elevation = float(np.degrees(np.arcsin(forward[2])))
    option = mujoco.MjvOption()
    option.geomgroup[:] = camera_lib.RENDER_GROUPS
    out = np.empty((len(qpos), self.size, self.size, 3), np.uint8)
    for t, q in enumerate(qpos):
      data.qpos[:] = q
      mujoco.mj_kinematics(model, data)
      self._renderer.update_scene(data, cam, option)
      out[t] = self._renderer.render()
    return out

  def close(self) -> None:
    if self._renderer is not None:
      self._renderer.close()
      self._renderer = None


def episode_views(env, params: dict, qpos, size: int, backend: str = "auto") -> tuple[list[np.ndarray], str]:
  """([N] third-person renders [T, size, size, 3] uint8, their caption) of N recorded episodes: `params` the
  episodes' parameters batched [N, ...] (`jax.vmap(env.episode_params)(reset_keys)`), `qpos` [N, T, nq].
  `backend` "off": ([None] * N, "") (videos without the panel)."""
  if backend == "off":
    return [None] * len(qpos), ""
  view = ThirdPerson(env, size, backend)
  try:
    params = jax.device_get(params)
    return [view(jax.tree.map(lambda x: x[i], params), qpos[i]) for i in range(len(qpos))], view.label
  finally:
    view.close()


def _gl_works(env) -> bool:
  """Whether MuJoCo can make an offscreen GL context here (a 16 px renderer of the env's model)."""
  try:
    import mujoco
    mujoco.Renderer(env.mj_model, 16, 16).close()
    return True
  except Exception:  # noqa: BLE001  (no display, no EGL / OSMesa library, a driver error: fall back)
    return False
