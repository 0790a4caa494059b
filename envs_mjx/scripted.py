"""Building blocks of the scripted finite-state controllers (pure JAX, vmappable).

A controller keeps `cstate = {"phase": int32, "t": int32 (steps in phase), "cmd": [14]}` plus
task-specific entries. Each step the task computes, for every phase, a goal (the 14-D target it
moves towards) and a `done` flag; `advance` moves to the next phase when the current one is done
(or its timeout passes), and `cmd` moves towards the current goal at a bounded speed, so the
servos see smooth targets. Touch enters only through the `force6d` argument of the task's `act`,
which the blind twin replaces by the task's `nominal_touch`.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from envs_mjx import env as env_lib

MAX_LIN_STEP = 0.015  # m per control step (0.375 m/s)
MAX_ANG_STEP = 0.15  # rad per control step
MAX_GRIP_STEP = 0.25


def init_cstate(**extra) -> dict:
  return {"phase": jnp.zeros((), jnp.int32), "t": jnp.zeros((), jnp.int32),
          "cmd": jnp.asarray(env_lib.HOME_ACTION), **extra}


def arm_goal(base_cmd, arm: str, pose7):
  """A 14-D goal equal to `base_cmd` with `arm`'s 7 entries replaced by `pose7`."""
  i = 0 if arm == "left" else 7
  return base_cmd.at[i:i + 7].set(pose7)


def pose7(pos, yaw=0.0, grip=0.0, roll=0.0, pitch=0.0):
  return jnp.concatenate([jnp.asarray(pos, jnp.float32),
                          jnp.stack([jnp.asarray(roll, jnp.float32), jnp.asarray(pitch, jnp.float32),
                                     jnp.asarray(yaw, jnp.float32), jnp.asarray(grip, jnp.float32)])])


_AXIS_STEP = {"x": MAX_LIN_STEP, "y": MAX_LIN_STEP, "z": MAX_LIN_STEP, "roll": MAX_ANG_STEP,
              "pitch": MAX_ANG_STEP, "yaw": MAX_ANG_STEP, "grip": MAX_GRIP_STEP}
_STEP = np.array([_AXIS_STEP[a] for a in env_lib.ARM_AXES] * len(env_lib.ARMS), np.float32)


def advance(cstate: dict, goals, done, timeouts=None, speed=None) -> dict:
  """Next controller state: go to phase + 1 when done[phase] (or timeout), move cmd to the goal.

  goals [n_phases, 14]; done [n_phases] bool; timeouts [n_phases] int (steps, 0 = none);
  speed: optional [n_phases] scale of the per-step motion limit.
  """
  n = goals.shape[0]
  phase, t = cstate["phase"], cstate["t"]
  over = jnp.zeros((), bool) if timeouts is None else (
      (jnp.asarray(timeouts)[phase] > 0) & (t >= jnp.asarray(timeouts)[phase]))
  go = (done[phase] | over) & (phase < n - 1)
  new_phase = jnp.where(go, phase + 1, phase)
  scale = 1.0 if speed is None else jnp.asarray(speed, jnp.float32)[new_phase]
  cmd = cstate["cmd"] + jnp.clip(goals[new_phase] - cstate["cmd"], -_STEP * scale, _STEP * scale)
  return {**cstate, "phase": new_phase, "t": jnp.where(go, 0, t + 1), "cmd": cmd}


def near(state_vec, goal, arm: str, tol_pos=0.01, tol_ang=0.1):
  """Whether `arm`'s measured pose (from the 14-D state) is within tolerance of the 14-D goal."""
  i = 0 if arm == "left" else 7
  dp = jnp.max(jnp.abs(state_vec[i:i + 3] - goal[i:i + 3]))
  da = jnp.max(jnp.abs(state_vec[i + 3:i + 6] - goal[i + 3:i + 6]))
  return (dp < tol_pos) & (da < tol_ang)


def wrap_yaw_sym(yaw, period):
  """Yaw folded into [-period/2, period/2): grasp yaw for an object symmetric under `period`."""
  return jnp.mod(yaw + period / 2, period) - period / 2


def quat_yaw(q):
  """Yaw of a (w, x, y, z) quaternion (for objects that only rotate about z)."""
  w, x, y, z = q[0], q[1], q[2], q[3]
  return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
