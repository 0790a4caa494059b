"""The env API: `make(name, **cfg) -> Env`, `Env.reset(key) -> State`, `Env.step(state, action)`.

Pure and vmappable (Brax / MuJoCo Playground style). One control step is 0.04 s (25 Hz) of
`substeps` physics steps run as a `lax.scan`; per-env hidden physical parameters live in
`state.params` and are written into the MJX model by the task's `apply` inside every step.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs_mjx import camera as camera_lib
from envs_mjx import language
from envs_mjx import scene as scene_lib
from envs_mjx import tactile
from envs_mjx.task import PRIVILEGED_DIM, Handles, TaskSpec

CONTROL_DT = 0.04
# The layout of the 14-D state and action (docs/interfaces.md), the one source of it: per arm, left then right,
# a pose target (position in m, orientation in rad) and the grip command in [0, 1].
ARM_AXES = ("x", "y", "z", "roll", "pitch", "yaw", "grip")
ARMS = ("left", "right")
ACTION_DIM = len(ARMS) * len(ARM_AXES)  # 14
GRIP_DIMS = tuple(i for i, axis in enumerate(ARM_AXES * len(ARMS)) if axis == "grip")  # (6, 13)
N_PADS = 4
N_CAMERAS = 3


@dataclasses.dataclass(frozen=True, kw_only=True)
class EnvConfig:
  """Options of `make` (all static)."""

  image_size: int = 32  # H = W of every camera
  render: bool = True  # False: `images` are zeros (scripted checks and physics benchmarks)
  depth: bool = False  # adds obs["depth"] [3, H, W] (off: it would read the hidden heights)
  timestep: float = 0.004  # physics step; substeps = CONTROL_DT / timestep
  sensor: tactile.SensorConfig = tactile.SensorConfig()
  horizon: int | None = None  # None: the task's default

  def __post_init__(self):
    def is_int(v):
      return isinstance(v, (int, np.integer)) and not isinstance(v, bool)

    if not is_int(self.image_size) or self.image_size < 1:
      raise ValueError(f"image_size={self.image_size!r}: expected an integer >= 1 (pixels per side)")
    if self.horizon is not None and (not is_int(self.horizon) or self.horizon < 1):
      raise ValueError(f"horizon={self.horizon!r}: expected an integer >= 1 (control steps) or None (the task's)")
    for name in ("render", "depth"):
      if not isinstance(getattr(self, name), bool):
        raise ValueError(f"{name}={getattr(self, name)!r}: expected True or False")
    if not isinstance(self.sensor, tactile.SensorConfig):
      raise ValueError(f"sensor={self.sensor!r}: expected a tactile.SensorConfig")
    t = self.timestep
    number = isinstance(t, (int, float)) and not isinstance(t, bool) and math.isfinite(t)
    substeps = CONTROL_DT / t if number and t > 0 else 0.0
    # whole substeps only, so a control step stays 0.04 s (0.1 used to give 0 substeps: a frozen simulator)
    if substeps < 1 - 1e-6 or abs(substeps - round(substeps)) > 1e-6 * substeps:
      raise ValueError(f"timestep={t!r}: expected a positive divisor of the {CONTROL_DT} s control step "
                       f"(e.g. 0.004 = 10 substeps, 0.002 = 20)")

  @property
  def substeps(self) -> int:
    return int(round(CONTROL_DT / self.timestep))


class State(NamedTuple):
  """One env's state (batched by vmap).

  data: mjx.Data; obs: observation dict (docs/interfaces.md); success: [n_stages] bool, sticky and
  ordered; stage: int32, sub-stages completed; params: per-env episode parameters (incl. hidden
  physics); task_state: the task's running quantities; reward: float (= stage); done: bool
  (horizon reached); info: {"rng", "step", "target" [14] (last valid action), "nonfinite_action"}.
  """

  data: Any
  obs: dict
  success: jax.Array
  stage: jax.Array
  params: dict
  task_state: dict
  reward: jax.Array
  done: jax.Array
  info: dict


def _home_action() -> np.ndarray:
  a = np.zeros(ACTION_DIM, np.float32)
  for i, arm in enumerate(scene_lib.ARMS):
    a[7 * i:7 * i + 3] = scene_lib.HOME[arm]
  return a


HOME_ACTION = _home_action()


class Env:
  """A task in the dual-gripper scene. Use `envs_mjx.make(name)`."""

  def __init__(self, spec: TaskSpec, cfg: EnvConfig = EnvConfig()):
    self.spec, self.cfg = spec, cfg
    builder = scene_lib.SceneBuilder(timestep=cfg.timestep)
    spec.build(builder)
    self.xml = builder.xml()
    self.mj_model = mujoco.MjModel.from_xml_string(self.xml)
    self.h = Handles(self.mj_model)
    self.mx = mjx.put_model(self.mj_model)
    self._d0 = mjx.make_data(self.mx)
    self.horizon = spec.horizon if cfg.horizon is None else cfg.horizon
    self.stage_names = spec.stage_names
    self.n_stages = len(spec.stage_names)
    self.tokenizer = language.tokenizer()
    self.instruction_tokens = np.stack([self.tokenizer.encode(s) for s in spec.sentences])
    self._pad_mask = np.asarray(spec.acting_pads, bool)
    self._dirs = np.stack([camera_lib.pixel_dirs(float(self.mj_model.cam_fovy[c]), cfg.image_size,
                                                 cfg.image_size) for c in self.h.cameras])
    # Actuator layout: per arm 6 pose actuators then 2 fingers (scene.SceneBuilder.xml).
    self._pose_joints = np.array([self.h.qadr(f"{a}_{j}") for a in scene_lib.ARMS
                                  for j in scene_lib.POSE_JOINTS])
    self._finger_q = np.array([[self.h.qadr(f"{a}_finger_{s}") for s in "ab"] for a in scene_lib.ARMS])
    self.controller = spec.controller(self.h)

  # ---- observation ------------------------------------------------------------------------
  def measured_state(self, d) -> jax.Array:
    """[14] measured pose + grip (1 = closed) of both arms."""
    pose = d.qpos[self._pose_joints].reshape(2, 6)
    grip = 1.0 - d.qpos[self._finger_q].sum(-1) / (2 * scene_lib.FINGER_TRAVEL)
    return jnp.concatenate([pose, grip[:, None]], -1).reshape(ACTION_DIM).astype(jnp.float32)

  def render(self, m, d, params) -> dict:
    """{"images": [3, H, W, 3]} (+ "depth" [3, H, W] when cfg.depth)."""
    n = self.cfg.image_size
    rgb = params.get("geom_rgb", jnp.asarray(self.h.base_rgb))
    out = camera_lib.render(m, d, self.h.cameras, rgb, self._dirs, n, n, depth=self.cfg.depth)
    if self.cfg.depth:
      return {"images": out[0], "depth": out[1]}
    return {"images": out}

  def privileged(self, m, d, params) -> jax.Array:
    """[PRIVILEGED_DIM] float32: the task's privileged target poses (docs/tasks.md), world frame."""
    p = jnp.asarray(self.spec.privileged(self.h, m, d, params), jnp.float32)
    if p.shape != (PRIVILEGED_DIM,):
      raise ValueError(f"task {self.spec.name!r}: privileged must have shape ({PRIVILEGED_DIM},), "
                       f"got {p.shape}")
    return p

  def observe(self, key, m, d, params) -> dict:
    touch = tactile.read(key, m, d, self.h.pad_geoms, scene_lib.PAD_HALF[:2], self.cfg.sensor)
    n = self.cfg.image_size
    if self.cfg.render:
      cams = self.render(m, d, params)
    else:
      cams = {"images": jnp.zeros((N_CAMERAS, n, n, 3), jnp.float32)}
      if self.cfg.depth:
        cams["depth"] = jnp.zeros((N_CAMERAS, n, n), jnp.float32)
    return {
        **cams,
        "state": self.measured_state(d),
        "tactile": touch,
        "contact": tactile.contact_label(touch["force6d"], self._pad_mask),
        "instruction": jnp.asarray(self.instruction_tokens)[params["instruction"]],
        # Always there (a diagnostic input the model ignores unless asked): perception vs control.
        "privileged": self.privileged(m, d, params),
    }

  def posed_observation(self, state: State, pose, key) -> dict:
    """The observation of `state`'s scene with both grippers' pose joints set to `pose` [2, 6] (x, y, z, roll,
    pitch, yaw per arm) and nothing simulated: kinematics and a render, for grounding scenes of the approach
    (`envs_mjx.scenes --along approach`). Objects stay where they are; a gripper placed into one is not pushed out."""
    m = self.spec.apply(self.h, self.mx, state.params)
    qpos = state.data.qpos.at[self._pose_joints].set(jnp.asarray(pose, jnp.float32).reshape(-1))
    d = mjx.forward(m, state.data.replace(qpos=qpos))
    return self.observe(key, m, d, state.params)

  # ---- reset / step -----------------------------------------------------------------------
  def reset(self, key) -> State:
    """A new episode: sample the task's parameters, place objects, grippers at home."""
    _, k_obs, k_rng = jax.random.split(key, 3)
    params = self.episode_params(key)
    m = self.spec.apply(self.h, self.mx, params)
    qpos = jnp.asarray(self.mj_model.qpos0).at[self._pose_joints].set(
        jnp.asarray(HOME_ACTION.reshape(2, 7)[:, :6].reshape(-1)))
    qpos = qpos.at[self._finger_q.reshape(-1)].set(scene_lib.FINGER_TRAVEL)
    qpos = self.spec.init_qpos(self.h, params, qpos)
    d = self._d0.replace(qpos=qpos, ctrl=self._ctrl(jnp.asarray(HOME_ACTION)))
    d = mjx.forward(m, d)
    obs = self.observe(k_obs, m, d, params)
    z = jnp.zeros((), jnp.float32)
    return State(
        data=d, obs=obs, success=jnp.zeros(self.n_stages, bool), stage=jnp.zeros((), jnp.int32),
        params=params, task_state=self.spec.init_task_state(self.h), reward=z, done=jnp.zeros((), bool),
        info={"rng": k_rng, "step": jnp.zeros((), jnp.int32), "target": jnp.asarray(HOME_ACTION),
              "nonfinite_action": jnp.zeros((), bool)})

  def episode_params(self, key) -> dict:
    """The episode parameters `reset(key)` samples (scene layout, colours, hidden physics): with the recorded
    qpos they re-render an episode after the fact (envs_mjx/third_person.py)."""
    return self.spec.sample(self.h, jax.random.split(key, 3)[0])

  def _ctrl(self, target) -> jax.Array:
    t = target.reshape(2, 7)
    pose = t[:, :6]
    fingers = scene_lib.FINGER_TRAVEL * (1.0 - jnp.clip(t[:, 6:7], 0.0, 1.0))
    return jnp.concatenate([pose, fingers, fingers], -1).reshape(-1)

  def clip_action(self, action) -> jax.Array:
    """Clip positions to the workspace and grip to [0, 1]; angles pass through."""
    a = action.reshape(2, 7)
    pos = jnp.clip(a[:, :3], scene_lib.WORKSPACE_LO, scene_lib.WORKSPACE_HI)
    return jnp.concatenate([pos, a[:, 3:6], jnp.clip(a[:, 6:], 0.0, 1.0)], -1).reshape(-1)

  def step(self, state: State, action) -> State:
    """One 0.04 s control step towards the absolute 14-D target `action`.

    Non-finite actions hold the last valid target and set info["nonfinite_action"]; so do finite ones
    whose ramp from the last target overflows (e.g. +-3e38 angles: target - last = inf), so `data.ctrl`
    stays finite.
    """
    action = jnp.asarray(action)
    if action.shape != (ACTION_DIM,):
      raise ValueError(f"action must have shape ({ACTION_DIM},) per env (vmap for batches), "
                       f"got {action.shape}")
    prev = state.info["target"]
    proposed = self.clip_action(jnp.where(jnp.isfinite(action), action, 0.0))
    finite = jnp.all(jnp.isfinite(action)) & jnp.all(jnp.isfinite(proposed - prev))
    target = jnp.where(finite, proposed, prev)
    m = self.spec.apply(self.h, self.mx, state.params)
    # The servo set-point ramps linearly from the last target to the new one over the substeps
    # (as a robot's interpolating controller does), so motion is smooth within a control step.
    n = self.cfg.substeps

    def substep(d, i):
      frac = (i + 1).astype(jnp.float32) / n
      d = d.replace(ctrl=self._ctrl(prev + frac * (target - prev)))
      return mjx.step(m, d), None

    d, _ = jax.lax.scan(substep, state.data, jnp.arange(n))
    rng, k_obs = jax.random.split(state.info["rng"])
    obs = self.observe(k_obs, m, d, state.params)
    now, task_state = self.spec.stages(self.h, m, d, state.params, state.task_state)
    # Ordered: stage k counts once k - 1 has been reached (now or before).
    success = state.success
    for k in range(self.n_stages):
      ok_prev = jnp.ones((), bool) if k == 0 else success[k - 1]
      success = success.at[k].set(success[k] | (now[k] & ok_prev))
    stage = jnp.sum(success).astype(jnp.int32)
    step = state.info["step"] + 1
    return state._replace(
        data=d, obs=obs, success=success, stage=stage, task_state=task_state,
        reward=stage.astype(jnp.float32), done=step >= self.horizon,
        info={"rng": rng, "step": step, "target": target, "nonfinite_action": ~finite})


def make(name: str, **cfg) -> Env:
  """The env of task `name`; keyword arguments are `EnvConfig` fields."""
  import envs_mjx.tasks as tasks_lib
  spec = tasks_lib.get(name)
  fields = {f.name for f in dataclasses.fields(EnvConfig)}
  bad = set(cfg) - fields
  if bad:
    raise TypeError(f"unknown EnvConfig option(s) {sorted(bad)}; valid: {sorted(fields)}")
  return Env(spec, EnvConfig(**cfg))
