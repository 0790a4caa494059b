"""obs["privileged"]: the target poses the scripted controller reads, for the perception diagnostic.

One compiled pick_place episode (2 envs, no cameras, cut after the lift) serves every check but
the shape check, which traces each task's `privileged` under `jax.eval_shape` (no physics compiled).
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

import envs_mjx
from envs_mjx import rollout
from envs_mjx.task import PRIVILEGED_DIM, TaskSpec
from envs_mjx.tasks import pick_place

N_ENVS = 2
HORIZON = 60  # control steps: enough for the scripted reach, grasp and lift (~45), not the place


@pytest.fixture(scope="module")
def env():
  return envs_mjx.make("pick_place", render=False)


@pytest.fixture(scope="module")
def frames(env):
  """Per-frame privileged vector, target body position (from xpos by name) and sub-stage flags."""
  bodies = jnp.array([env.h.body(o) for o in pick_place.OBJECTS])

  def record(state, action):
    p = state.params
    return {"privileged": state.obs["privileged"], "target_xpos": state.data.xpos[bodies[p["target"]]],
            "success": state.success, "target": p["target"], "obj_xy": p["obj_xy"], "plate_xy": p["plate_xy"],
            "plate": p["plate"]}

  fn = jax.jit(jax.vmap(lambda k: rollout.episode(env, k, record=record, horizon=HORIZON)[1]))
  return jax.tree.map(np.asarray, fn(rollout.episode_keys(0, N_ENVS)))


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


def test_at_reset_the_privileged_target_is_the_target_body(frames):
  priv = frames["privileged"][:, 0]  # frame 0 = the observation of reset
  assert priv.shape == (N_ENVS, PRIVILEGED_DIM) and priv.dtype == np.float32
  assert np.all(np.isfinite(frames["privileged"]))
  np.testing.assert_allclose(priv[:, :3], frames["target_xpos"][:, 0], atol=1e-6)
  # ... which is where the episode's parameters put it, resting on the table
  tgt = frames["target"][:, 0]
  np.testing.assert_allclose(priv[:, :2], frames["obj_xy"][np.arange(N_ENVS), 0, tgt], atol=2e-3)
  np.testing.assert_allclose(priv[:, 2], pick_place.REST_Z[tgt], atol=2e-3)
  np.testing.assert_allclose(priv[:, 3] ** 2 + priv[:, 4] ** 2, 1.0, atol=1e-5)  # (cos, sin) of a yaw
  plate = frames["plate_xy"][np.arange(N_ENVS), 0, frames["plate"][:, 0]]
  np.testing.assert_allclose(priv[:, 5:7], plate, atol=1e-6)
  np.testing.assert_array_equal(priv[:, 7], 0.0)


def test_the_privileged_vector_changes_across_reset_keys(frames):
  priv = frames["privileged"][:, 0]
  assert np.abs(priv[0] - priv[1]).max() > 1e-2


def test_the_privileged_target_moves_with_the_grasped_object(frames):
  priv, xpos, grasped = frames["privileged"], frames["target_xpos"], frames["success"][..., 0]
  np.testing.assert_allclose(priv[..., :3], xpos, atol=1e-6)  # every frame, not only at reset
  assert grasped[:, -1].all(), "the scripted controller should have grasped and lifted within HORIZON"
  # while held, the vector rises with the object (a fast env has already set it down again)
  lift = np.where(grasped, priv[..., 2] - priv[:, :1, 2], 0.0).max(1)
  assert np.all(lift > 0.08), lift
  # the grasp yaw and the plate stay put while the object travels
  np.testing.assert_allclose(priv[:, -1, 3:], priv[:, 0, 3:], atol=1e-6)
