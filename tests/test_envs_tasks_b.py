"""The bimanual contact-rich tasks: wipe_vase, unscrew_lid, unzip_bag.

Per task one jitted program runs a few scripted episodes side by side (vmap over envs, scan over
time): the touch-reactive controller on a randomly sampled env and on a hard one (hidden
parameters far from nominal), and the blind twin on the same hard env. It shows, with a single
CPU compile per task, that reset/step run under jit with the documented shapes and no NaN, that
touch passes every sub-stage, and that without touch the grasps still succeed but the contact
stage does not. Rates over hundreds of episodes: `python -m envs_mjx.demo_check`.
"""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
from envs_mjx.tasks import unscrew_lid, unzip_bag, wipe_vase

# Hidden parameters of the "hard" env: far enough from nominal that the blind twin must fail.
HARD = {
    "unscrew_lid": {"lid_friction": 0.3},  # a stiff lid slips in the light nominal grip
    "wipe_vase": {"radius": wipe_vase.R0 + 0.0045},  # a larger belly: the nominal depth presses too hard
    "unzip_bag": {"heading": 0.3, "curvature": 5.0},  # the track turns away from the straight pull
}
TASKS = tuple(HARD)


@functools.lru_cache(maxsize=None)
def _env(name):
  return envs_mjx.make(name, render=False)


def _episodes(env, keys, blind, hard):
  """Final states of scripted episodes; blind [n] bool; hard [n] bool selects the HARD params."""
  ctl = env.controller
  over = HARD[env.spec.name]

  def one(key, blind, hard):
    state = env.reset(key)
    params = dict(state.params)
    for k, v in over.items():
      params[k] = jnp.where(hard, jnp.asarray(v, params[k].dtype), params[k])
    state = state._replace(params=params)

    def body(carry, _):
      state, c = carry
      touch = jnp.where(blind, ctl.nominal_touch(c, state), state.obs["tactile"]["force6d"])
      action, c = ctl.act(c, state, touch)
      return (env.step(state, action), c), None

    (state, _), _ = jax.lax.scan(body, (state, ctl.init(state)), None, length=env.horizon)
    return state

  return jax.jit(jax.vmap(one))(keys, blind, hard)


@functools.lru_cache(maxsize=None)
def _run(name):
  env = _env(name)
  keys = jax.random.split(jax.random.PRNGKey(3), 3)
  blind = jnp.array([False, False, True])
  hard = jnp.array([False, True, True])
  return env, jax.device_get(_episodes(env, keys, blind, hard))


@pytest.mark.parametrize("name", TASKS)
def test_rollout_shapes_and_no_nan(name):
  env, states = _run(name)
  obs = states.obs
  n = 3
  assert obs["images"].shape == (n, 3, 32, 32, 3)
  assert obs["state"].shape == (n, 14)
  assert obs["tactile"]["force6d"].shape == (n, 4, 6)
  assert obs["tactile"]["marker2d"].shape == (n, 4, 63, 2)
  assert obs["tactile"]["vt_image"].shape == (n, 4, 16, 16, 3)
  assert obs["contact"].shape == (n,)
  assert obs["instruction"].shape == (n, 16) and obs["instruction"].dtype == np.int32
  assert states.success.shape == (n, len(env.stage_names))
  for x in (states.data.qpos, states.data.qvel, obs["state"], obs["tactile"]["force6d"]):
    assert np.all(np.isfinite(np.asarray(x)))
  assert np.all(np.asarray(states.info["step"]) == env.horizon)


@pytest.mark.parametrize("name", TASKS)
def test_touch_passes_every_stage(name):
  env, states = _run(name)
  success = np.asarray(states.success)
  assert success[0].all(), dict(zip(env.stage_names, success[0]))  # sampled env
  assert success[1].all(), dict(zip(env.stage_names, success[1]))  # hard env


@pytest.mark.parametrize("name", TASKS)
def test_blind_grasps_but_fails_contact_stage(name):
  env, states = _run(name)
  success = np.asarray(states.success)[2]
  k = env.spec.contact_stage
  assert success[:k].all(), dict(zip(env.stage_names, success))
  assert not success[k:].any(), dict(zip(env.stage_names, success))


@pytest.mark.parametrize("name", TASKS)
def test_sampling_is_seeded_and_hidden_params_vary(name):
  env = _env(name)
  keys = jax.random.split(jax.random.PRNGKey(0), 32)
  sample = jax.jit(jax.vmap(lambda k: env.spec.sample(env.h, k)))
  a, b = sample(keys), sample(keys)
  for k in a:
    np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]))
  for k in HARD[name]:
    v = np.asarray(a[k])
    assert v.std() > 0, k  # a hidden parameter really varies per env
  assert len(np.unique(np.asarray(a["instruction"]))) > 1
  assert np.all(np.asarray(a["instruction"]) < len(env.spec.sentences))


def test_registered():
  for name in TASKS:
    assert name in envs_mjx.tasks()
  with pytest.raises(ValueError, match="valid tasks"):
    envs_mjx.make("unscrew_the_bag")
  assert unscrew_lid.SPEC.contact_stage == 2 and unzip_bag.SPEC.contact_stage == 2


def test_two_arms_names_the_bimanual_tasks():
  """`TaskSpec.two_arms`: these three tasks, none of the one-arm ones (which scenes and Fig. 3 read it for)."""
  from envs_mjx.tasks import open_drawer, pick_place, stamp
  assert all(m.SPEC.two_arms for m in (unscrew_lid, unzip_bag, wipe_vase))
  assert not any(m.SPEC.two_arms for m in (open_drawer, pick_place, stamp))
