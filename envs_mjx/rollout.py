"""Episodes: one runner (`run_episode`: `lax.scan` over the controller's ticks) for any controller, batched by
`jax.vmap` over envs and chunked to bounded memory.

A `Controller` is what drives an episode: the task's scripted oracle (`scripted_controller`, one action per
tick) or a policy (`train.evaluate`: a fresh action chunk per tick, of which the first few are executed).
"""
from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from envs_mjx.env import Env, State


class Controller(NamedTuple):
  """`init(state) -> carry` at reset; `act(carry, state) -> (actions [n, 14], carry, info)` each tick: the `n`
  actions (fixed per controller) run before the next tick, `info` (any pytree) goes to the frame records."""

  init: Callable[[State], Any]
  act: Callable[[Any, State], tuple[jax.Array, Any, Any]]


def run_episode(env: Env, controller: Controller, key, ticks: int, record: Callable | None = None):
  """One episode (vmap it): reset from `key`, then `ticks` ticks of `controller`, each stepping the env through
  its actions. `record(state, action, next_state, info) -> frame` (a pytree) per control step, or None.

  Returns (final State, frames `[ticks * n, ...]` or None).
  """
  state = env.reset(key)

  def tick(carry, _):
    state, c = carry
    actions, c, info = controller.act(c, state)

    def control_step(s, action):
      nxt = env.step(s, action)
      return nxt, (record(s, action, nxt, info) if record is not None else None)

    state, frames = jax.lax.scan(control_step, state, actions)
    return (state, c), frames

  (state, _), frames = jax.lax.scan(tick, (state, controller.init(state)), None, length=ticks)
  return state, jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), frames)  # [ticks, n, ...] -> [T, ...]


def scripted_policy(env: Env, blind: bool = False):
  """(init(state) -> cstate, act(cstate, state) -> (action, cstate)) of the task's controller.

  Blind: the controller's touch input is its own nominal expectation instead of the sensor.
  """
  ctl = env.controller

  def act(c, state):
    touch = ctl.nominal_touch(c, state) if blind else state.obs["tactile"]["force6d"]
    return ctl.act(c, state, touch)

  return ctl.init, act


def scripted_controller(env: Env, blind: bool = False) -> Controller:
  """The task's scripted oracle (`scripted_policy`) as a `Controller`: one action per tick."""
  init, act = scripted_policy(env, blind)

  def tick(c, state):
    action, c = act(c, state)
    return action[None], c, None

  return Controller(init, tick)


def to_uint8(x):
  """[0, 1] floats -> uint8 (images are stored as bytes)."""
  return jnp.round(jnp.clip(x, 0.0, 1.0) * 255).astype(jnp.uint8)


def record_frame(state, action) -> dict:
  """The per-frame record written to shards (observation before `action`, the action).

  Images and vt_image are converted to uint8 inside the jitted rollout to keep memory small.
  """
  obs = state.obs
  return {"images": to_uint8(obs["images"]), "state": obs["state"], "action": action,
          "force6d": obs["tactile"]["force6d"], "marker2d": obs["tactile"]["marker2d"],
          "vt_image": to_uint8(obs["tactile"]["vt_image"]), "contact": obs["contact"],
          "privileged": obs["privileged"], "stage": state.stage, "success": state.success}


def episode(env: Env, key, blind: bool = False, record: Callable | None = record_frame,
            horizon: int | None = None, noise=None):
  """One scripted episode (vmap it): (final State, per-frame records `record(state, action)` [T, ...] or None).

  noise: an `envs_mjx.dart.ActionNoise` (or None): the env executes the oracle's command plus that noise and the
  record's action is the clean command (DART demos)."""
  if noise is None:
    controller = scripted_controller(env, blind)
    frame = None if record is None else (lambda s, action, nxt, info: record(s, action))
  else:
    from envs_mjx.dart import noisy_scripted_controller  # dart builds on this module
    controller = noisy_scripted_controller(env, noise, blind)
    frame = None if record is None else (lambda s, action, nxt, clean: record(s, clean))
  return run_episode(env, controller, key, horizon or env.horizon, frame)


@functools.lru_cache(maxsize=None)
def batched_episode(env: Env, blind: bool, recorded: bool, noise=None):
  """A jitted `keys [n, 2] -> (final states, frames [n, T, ...])` for one env (`noise`: `episode`'s)."""
  rec = record_frame if recorded else None
  return jax.jit(jax.vmap(lambda k: episode(env, k, blind, rec, noise=noise)))


def episode_keys(seed: int, n: int, salt: int = 0):
  """Per-episode keys: episode i's key depends only on (seed, salt, i), never on the chunking."""
  base = jax.random.fold_in(jax.random.PRNGKey(seed), salt)
  return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(n))


def run_chunked(env: Env, seed: int, episodes: int, chunk: int, blind: bool = False,
                recorded: bool = False, on_chunk: Callable | None = None, salt: int = 0, noise=None):
  """Roll out `episodes` in chunks of `chunk` envs; calls on_chunk(start, states, frames). `noise`: `episode`'s.

  Returns the per-episode final success flags [episodes, n_stages] (host numpy).
  """
  import numpy as np
  fn = batched_episode(env, blind, recorded, noise)
  keys = episode_keys(seed, episodes, salt)
  out = []
  for start in range(0, episodes, chunk):
    k = keys[start:start + chunk]
    n = k.shape[0]
    if n < chunk:  # pad the last chunk so the compiled shape is reused
      k = jnp.concatenate([k, jnp.repeat(k[-1:], chunk - n, 0)])
    states, frames = fn(k)
    if n < chunk:
      states, frames = jax.tree.map(lambda x: x[:n], (states, frames))
    if on_chunk is not None:
      on_chunk(start, states, frames)
    out.append(np.asarray(states.success))
  return np.concatenate(out)
