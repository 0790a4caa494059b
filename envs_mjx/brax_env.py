"""Our tasks as `brax.envs.Env`s, so Brax's wrappers (episode length, auto-reset, vmap) and its training
loops (PPO, SAC) run on them.

    from envs_mjx import brax_env
    env = brax_env.BraxTask("stamp")                  # obs: a flat state vector; actions in [-1, 1]^14
    state = jax.jit(env.reset)(key)                   # brax.envs.State
    state = jax.jit(env.step)(state, action)          # reward = stage progress; done = all stages reached
    brax_env.register()                               # brax.envs.get_environment("atvla_stamp")

    from brax.training.agents.ppo import train as ppo
    make_policy, params, metrics = ppo.train(env, num_timesteps=..., episode_length=env.horizon, ...)

`state.pipeline_state` is the `envs_mjx.State` underneath (physics, sticky sub-stage successes, the env's
rng), so anything that reads our env reads it there. Observations (`obs=`):
- "state": [OBS_DIM] float32 = measured state (14), symlog force6d of the four pads (24), contact label (1),
  privileged target poses (8), fraction of sub-stages reached (1). Cameras are not rendered.
- "vision": Brax's pixel convention {"pixels/head", "pixels/left_wrist", "pixels/right_wrist": [H, W, 3],
  "state": [OBS_DIM]} (Brax's vision PPO reads the "pixels/" keys).
- "raw": the envs_mjx observation dict as is (docs/interfaces.md), for our own policies.
Actions (`action=`): "delta" (default; what an RL policy in [-1, 1] drives): pose target += action *
(`pos_step` m, `angle_step` rad) from the last target, grip = (action + 1) / 2; "absolute": the 14-D
env target (docs/interfaces.md) as is, for a VLA or a scripted controller.
Rewards (`reward=`): "progress" (default): sub-stages newly reached this step, so an episode's return is the
number of stages it reached; "stage": sub-stages reached so far, every step (the env's own reward).
`done` is the task completed (all stages); the time limit is Brax's `EpisodeWrapper` (`episode_length`,
`env.horizon` = the task's), which marks it as a truncation. metrics: "stage", "success", "contact",
"nonfinite_action".

Brax 0.14.2's training loops call `jax.device_put_replicated`, which jax 0.10 no longer exports; call
`restore_device_put_replicated()` once before `ppo.train` (explicit, never done on import).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from brax import envs as brax_envs

import envs_mjx
from envs_mjx import env as env_lib
from envs_mjx import scene as scene_lib
from envs_mjx.task import PRIVILEGED_DIM

OBS_MODES = ("state", "vision", "raw")
ACTION_MODES = ("delta", "absolute")
REWARDS = ("progress", "stage")
OBS_DIM = env_lib.ACTION_DIM + env_lib.N_PADS * 6 + 1 + PRIVILEGED_DIM + 1  # 48
_AXES = env_lib.ARM_AXES * len(env_lib.ARMS)  # what each of the 14 action dims is
_POSE = jnp.asarray([a in ("x", "y", "z") for a in _AXES], bool)
_ANGLE = jnp.asarray([a in ("roll", "pitch", "yaw") for a in _AXES], bool)
_GRIP = jnp.asarray([a == "grip" for a in _AXES], bool)


def _symlog(x):
  return jnp.sign(x) * jnp.log1p(jnp.abs(x))


class BraxTask(brax_envs.Env):
  """One envs_mjx task behind Brax's `Env` interface (reset / step on `brax.envs.State`).

  `task`: a task name (`envs_mjx.tasks()`); `env_options`: `envs_mjx.EnvConfig` fields (image_size,
  horizon, sensor, ...); cameras are rendered only when the observation needs them.
  """

  def __init__(self, task: str, *, obs: str = "state", action: str = "delta", reward: str = "progress",
               pos_step: float = 0.02, angle_step: float = 0.1, **env_options):
    for name, value, allowed in (("obs", obs, OBS_MODES), ("action", action, ACTION_MODES),
                                 ("reward", reward, REWARDS)):
      if value not in allowed:
        raise ValueError(f"{name}={value!r}: expected one of {allowed}")
    env_options.setdefault("render", obs != "state")
    self.env = envs_mjx.make(task, **env_options)
    self.task, self.obs_mode, self.action_mode, self.reward_mode = task, obs, action, reward
    self.pos_step, self.angle_step = pos_step, angle_step
    self.horizon = self.env.horizon

  # ---- brax.envs.Env ----------------------------------------------------------------------------
  def reset(self, rng: jax.Array) -> brax_envs.State:
    s = self.env.reset(rng)
    zero = jnp.zeros((), jnp.float32)
    return brax_envs.State(pipeline_state=s, obs=self._observe(s), reward=zero, done=zero,
                           metrics=self._metrics(s), info={})

  def step(self, state: brax_envs.State, action: jax.Array) -> brax_envs.State:
    prev = state.pipeline_state
    s = self.env.step(prev, self.target(prev, action))
    if self.reward_mode == "progress":
      reward = (s.stage - prev.stage).astype(jnp.float32)
    else:
      reward = s.stage.astype(jnp.float32)
    done = jnp.all(s.success).astype(jnp.float32)
    return state.replace(pipeline_state=s, obs=self._observe(s), reward=reward, done=done,
                         metrics=self._metrics(s))

  @property
  def observation_size(self):
    if self.obs_mode == "state":
      return OBS_DIM
    shapes = jax.eval_shape(lambda key: self._observe(self.env.reset(key)), jax.random.PRNGKey(0))
    return jax.tree.map(lambda x: x.shape, shapes)

  @property
  def action_size(self) -> int:
    return env_lib.ACTION_DIM

  @property
  def backend(self) -> str:
    return "mjx"

  # ---- the mapping ------------------------------------------------------------------------------
  def target(self, s: env_lib.State, action: jax.Array) -> jax.Array:
    """The 14-D absolute env target of `action` from the env state `s` (see the module doc)."""
    if self.action_mode == "absolute":
      return action
    a = jnp.clip(action, -1.0, 1.0)
    step = jnp.where(_POSE, self.pos_step, jnp.where(_ANGLE, self.angle_step, 0.0))
    moved = s.info["target"] + a * step
    return jnp.where(_GRIP, (a + 1.0) / 2.0, moved)

  def state_vector(self, s: env_lib.State) -> jax.Array:
    """[OBS_DIM]: state, symlog force6d, contact, privileged, stage fraction."""
    o = s.obs
    return jnp.concatenate([o["state"], _symlog(o["tactile"]["force6d"]).reshape(-1), o["contact"][None],
                            o["privileged"], (s.stage / self.env.n_stages)[None].astype(jnp.float32)])

  def _observe(self, s: env_lib.State):
    if self.obs_mode == "raw":
      return s.obs
    vec = self.state_vector(s)
    if self.obs_mode == "state":
      return vec
    views = {f"pixels/{name}": s.obs["images"][i] for i, name in enumerate(scene_lib.CAMERA_NAMES)}
    return {**views, "state": vec}

  def _metrics(self, s: env_lib.State) -> dict:
    return {"stage": s.stage.astype(jnp.float32), "success": jnp.all(s.success).astype(jnp.float32),
            "contact": s.obs["contact"], "nonfinite_action": s.info["nonfinite_action"].astype(jnp.float32)}


def restore_device_put_replicated() -> bool:
  """Put `jax.device_put_replicated` back (jax's own implementation) for Brax's training loops; True if it
  was missing. Without it, `brax.training.agents.ppo.train` fails on jax >= 0.10 with an AttributeError."""
  try:
    jax.device_put_replicated  # noqa: B018
    return False
  except AttributeError:
    from jax._src import api
    jax.device_put_replicated = api.device_put_replicated
    return True


def register(prefix: str = "atvla_") -> list[str]:
  """Register every task with Brax (`brax.envs.get_environment(prefix + task, **options)`); returns the names."""
  import envs_mjx.tasks as tasks_lib

  names = []
  for task in tasks_lib.names():
    brax_envs.register_environment(prefix + task, lambda task=task, **kw: BraxTask(task, **kw))
    names.append(prefix + task)
  return names
