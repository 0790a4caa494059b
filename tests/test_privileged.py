"""obs["privileged"]: the target poses the scripted controller reads, for the perception diagnostic.

The checks that need no episode: each task's `privileged` traced under `jax.eval_shape` (no physics compiled) and
the default's zeros. The checks along pick_place's scripted episodes are in `test_envs_pick_place.py`, on its one
compiled batch.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

import envs_mjx
from envs_mjx.task import PRIVILEGED_DIM, TaskSpec


def test_every_task_returns_a_privileged_vector_of_the_fixed_size():
  for name in envs_mjx.tasks():
    env = envs_mjx.make(name, render=False)
    d0 = mjx.make_data(env.mx)

    def privileged(key, env=env, d0=d0):
      params = env.spec.sample(env.h, key)
      return env.privileged(env.spec.apply(env.h, env.mx, params), d0, params)

    out = jax.eval_shape(privileged, jax.random.PRNGKey(0))
    assert out.shape == (PRIVILEGED_DIM,) and out.dtype == jnp.float32, name


def test_a_task_without_privileged_reads_zeros():
  default = next(f.default for f in dataclasses.fields(TaskSpec) if f.name == "privileged")
  np.testing.assert_array_equal(default(None, None, None, {}), np.zeros(PRIVILEGED_DIM, np.float32))
