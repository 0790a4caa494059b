"""envs_mjx: the MuJoCo MJX simulation suite (dual floating grippers, touch, cameras, language).

    env = envs_mjx.make("stamp")
    state = jax.jit(env.reset)(key)
    state = jax.jit(env.step)(state, action)   # action [14]; vmap both for batches
"""
from envs_mjx import xla_cpu as _xla_cpu
from envs_mjx import quiet_imports as _quiet_imports

_xla_cpu.apply()  # before anything creates JAX's CPU backend

with _quiet_imports.without_missing_warp_notice():  # mujoco.mjx prints two lines when warp is not installed
  import mujoco.mjx  # noqa: F401

from envs_mjx.env import CONTROL_DT, Env, EnvConfig, State, make  # noqa: F401
from envs_mjx import tasks  # noqa: F401  (callable: `envs_mjx.tasks()` lists the task names)
