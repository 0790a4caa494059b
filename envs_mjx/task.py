"""The TaskSpec contract every task module implements (see docs/tasks.md).

A task is a frozen table of pure functions; the env (`envs_mjx.env.Env`) owns the robot, the
physics loop, touch, cameras, language and the sub-stage bookkeeping. All task functions take the
resolved `Handles` first (static ids; safe to close over) and must be pure and vmappable.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs_mjx import scene as scene_lib

# Size of obs["privileged"]: the largest task layout is 7 (single-arm: target xyz, grasp yaw as
# (cos, sin), goal xy); bimanual tasks use 6 (two xyz). One fixed size lets one model read every
# task; 8 leaves a zero slot rather than an odd width.
PRIVILEGED_DIM = 8


class Handles:
  """Static name -> id lookups on the compiled MjModel, plus the default per-geom colours."""

  def __init__(self, mj_model: mujoco.MjModel):
    self.mj_model = mj_model
    self.base_rgb = np.asarray(mj_model.geom_rgba[:, :3], np.float32)
    self.pad_geoms = tuple(self.geom(n) for n in scene_lib.PAD_NAMES)
    self.cameras = tuple(self.camera(n) for n in scene_lib.CAMERA_NAMES)

  def _id(self, kind, name: str) -> int:
    i = mujoco.mj_name2id(self.mj_model, kind, name)
    if i < 0:
      raise KeyError(f"no {kind.name[4:].lower()} named {name!r} in the scene")
    return int(i)

  def geom(self, name: str) -> int:
    return self._id(mujoco.mjtObj.mjOBJ_GEOM, name)

  def body(self, name: str) -> int:
    return self._id(mujoco.mjtObj.mjOBJ_BODY, name)

  def camera(self, name: str) -> int:
    return self._id(mujoco.mjtObj.mjOBJ_CAMERA, name)

  def joint(self, name: str) -> int:
    return self._id(mujoco.mjtObj.mjOBJ_JOINT, name)

  def qadr(self, joint: str) -> int:
    """Start of the joint's slice of qpos (a free joint has 7 entries: xyz + wxyz quaternion)."""
    return int(self.mj_model.jnt_qposadr[self.joint(joint)])

  def dadr(self, joint: str) -> int:
    """Start of the joint's slice of qvel."""
    return int(self.mj_model.jnt_dofadr[self.joint(joint)])

  def pair(self, geom1: str, geom2: str) -> int:
    """Index of an explicit `<pair>` (for per-env pair_friction / pair_solref)."""
    g1, g2 = self.geom(geom1), self.geom(geom2)
    for i in range(self.mj_model.npair):
      if {int(self.mj_model.pair_geom1[i]), int(self.mj_model.pair_geom2[i])} == {g1, g2}:
        return i
    raise KeyError(f"no contact pair {geom1!r} - {geom2!r}")


class Controller(NamedTuple):
  """A scripted finite-state controller and what it would feel in the nominal world.

  `TaskSpec.controller(h)` builds one; the functions close over the Handles `h`.
  init(state) -> cstate (pytree)
  act(cstate, state, force6d [4, 6]) -> (action [14], cstate)
      reads privileged sim state from `state` (data, params) to reach and grasp, and touch only
      through `force6d` (the real reading, or `nominal_touch` for the blind twin).
  nominal_touch(cstate, state) -> force6d [4, 6]
      the reading the controller expects when every hidden parameter is at its nominal value,
      computed from the controller's own commands; it must not read hidden parameters.
  """

  init: Callable[..., Any]
  act: Callable[..., Any]
  nominal_touch: Callable[..., Any]


def _identity_apply(h, m, params):
  return m


def _no_task_state(h):
  return {}


def _no_privileged(h, m, d, params):
  return jnp.zeros(PRIVILEGED_DIM, jnp.float32)


@dataclasses.dataclass(frozen=True, kw_only=True)
class TaskSpec:
  """One task. Required: name, stage_names, build, sample, init_qpos, stages, controller, sentences.

  name: registry name.
  stage_names: ordered sub-stages; the env makes them sticky and ordered.
  contact_stage: index of the sub-stage touch decides (None for non-contact-rich tasks).
  acting_pads: [4] pad mask for the contact label (left_a, left_b, right_a, right_b).
  horizon: control steps per episode (0.04 s each).
  physics: revision of the task's physics, bumped when a fix changes its rollouts (0 = as first built), so that
      results measured before the fix are not paired with rollouts after it (`train.paper` keys its cells by it).
  sentences: every instruction of the task (`language.sentences`); params["instruction"] indexes it.
  build(scene): add bodies, pairs, assets to the `SceneBuilder`.
  sample(h, key) -> params: per-env episode parameters: poses, colours ("geom_rgb" [ngeom, 3]
      optional), hidden physical parameters, "instruction" (int32). Arrays only.
  apply(h, m, params) -> m: write per-env physical parameters into the MJX model (`m.replace`);
      called inside reset and every step, so it must be cheap and pure.
  init_qpos(h, params, qpos) -> qpos: place the task's objects (the grippers are already home).
  init_task_state(h) -> dict: running quantities for stage checks (dwell counters, peak force).
  stages(h, m, d, params, task_state) -> (done_now [n_stages] bool, task_state): instantaneous
      sub-stage conditions from sim state; called once per control step after physics.
  controller(h) -> Controller.
  privileged(h, m, d, params) -> [PRIVILEGED_DIM] float32: what the scripted controller reads from
      privileged sim state to reach and grasp, in the world frame (obs["privileged"]; a diagnostic
      input, never the hidden physical parameters). Layouts: `privileged_one_arm` /
      `privileged_two_arms`. Default: zeros.
  """

  name: str
  stage_names: tuple[str, ...]
  sentences: tuple[str, ...]
  build: Callable[..., None]
  sample: Callable[..., dict]
  init_qpos: Callable[..., jax.Array]
  stages: Callable[..., Any]
  controller: Callable[..., Controller]
  apply: Callable[..., Any] = _identity_apply
  init_task_state: Callable[..., dict] = _no_task_state
  privileged: Callable[..., jax.Array] = _no_privileged
  contact_stage: int | None = None
  acting_pads: tuple[bool, bool, bool, bool] = (False, False, True, True)
  horizon: int = 150
  physics: int = 0

  @property
  def two_arms(self) -> bool:
    """Whether both arms act: a two-arm task's first sub-stage is the left arm's grasp ("left_grasp") and its
    privileged layout is `privileged_two_arms`; a one-arm task acts with the right arm (`privileged_one_arm`)."""
    return "left_grasp" in self.stage_names


# ---- helpers tasks share -------------------------------------------------------------------

def set_free(qpos, adr: int, pos, yaw=0.0):
  """Write a free joint's position and a yaw-only orientation into qpos at address `adr`."""
  quat = jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])
  return qpos.at[adr:adr + 3].set(pos).at[adr + 3:adr + 7].set(quat)


def uniform(key, lo, hi, shape=()):
  return jax.random.uniform(key, shape, minval=jnp.asarray(lo, jnp.float32),
                            maxval=jnp.asarray(hi, jnp.float32))


def gripper_pose(h: Handles, d, arm: str):
  """Measured [x, y, z, rx, ry, rz] of one gripper (its joint positions)."""
  a = h.qadr(f"{arm}_x")
  return d.qpos[a:a + 6]


def step_towards(current, goal, max_step):
  """Move `current` towards `goal` by at most `max_step` (per element): smooth scripted motion."""
  return current + jnp.clip(goal - current, -max_step, max_step)


def pad_normal(force6d):
  """[4] magnitude of each pad's normal force."""
  return jnp.linalg.norm(force6d[:, :3], axis=-1)


def privileged_one_arm(pos, grasp_yaw, goal_xy=None):
  """[PRIVILEGED_DIM] layout of a one-arm task: [x, y, z, cos yaw, sin yaw, goal x, goal y, 0].

  pos [3]: the object (or handle) the gripper reaches; grasp_yaw: the folded yaw the controller
  grasps with; goal_xy [2]: where the object goes (zeros where the task has none).
  """
  goal = jnp.zeros(2) if goal_xy is None else jnp.asarray(goal_xy)[:2]
  yaw = jnp.asarray(grasp_yaw, jnp.float32)
  out = jnp.concatenate([jnp.asarray(pos)[:3], jnp.stack([jnp.cos(yaw), jnp.sin(yaw)]), goal])
  return jnp.pad(out.astype(jnp.float32), (0, PRIVILEGED_DIM - out.shape[0]))


def privileged_two_arms(left_pos, right_pos):
  """[PRIVILEGED_DIM] layout of a bimanual task: [left xyz, right xyz, 0, 0].

  left_pos / right_pos [3]: the objects the left / right gripper reaches first.
  """
  out = jnp.concatenate([jnp.asarray(left_pos)[:3], jnp.asarray(right_pos)[:3]]).astype(jnp.float32)
  return jnp.pad(out, (0, PRIVILEGED_DIM - out.shape[0]))
