"""stamp, pick_place, open_drawer: jitted scripted rollouts reach their sub-stages, no NaN."""
import numpy as np
import pytest

import envs_mjx
from envs_mjx import rollout

TASKS = ("stamp", "pick_place", "open_drawer")
N_ENVS = 4


@pytest.fixture(scope="module", params=TASKS)
def run(request):
  """One compiled, vmapped scripted episode per task (reset + every step inside one jit)."""
  env = envs_mjx.make(request.param, render=False)
  fn = rollout.batched_episode(env, False, True)
  states, frames = fn(rollout.episode_keys(0, N_ENVS))
  return env, states, frames


def test_rollout_shapes_and_no_nan(run):
  env, states, frames = run
  t = env.horizon
  assert frames["state"].shape == (N_ENVS, t, 14)
  assert frames["action"].shape == (N_ENVS, t, 14)
  assert frames["force6d"].shape == (N_ENVS, t, 4, 6)
  assert frames["marker2d"].shape == (N_ENVS, t, 4, 63, 2)
  assert frames["vt_image"].shape == (N_ENVS, t, 4, 16, 16, 3)
  assert frames["success"].shape == (N_ENVS, t, env.n_stages)
  for k in ("state", "action", "force6d", "marker2d", "contact"):
    assert np.all(np.isfinite(np.asarray(frames[k]))), k
  assert np.all(np.isfinite(np.asarray(states.data.qpos)))


def test_scripted_controller_reaches_every_sub_stage(run):
  env, states, _ = run
  rates = np.asarray(states.success).mean(0)
  assert np.all(rates >= 0.75), dict(zip(env.stage_names, rates))


def test_stages_are_ordered_and_sticky(run):
  _, _, frames = run
  succ = np.asarray(frames["success"])
  assert np.all(np.diff(succ.astype(int), axis=1) >= 0)  # never un-done
  assert np.all(succ[..., 1:] <= succ[..., :-1])  # stage k only after k - 1
  np.testing.assert_array_equal(np.asarray(frames["stage"]), succ.sum(-1))


def test_contact_label_follows_the_acting_pads(run):
  env, _, frames = run
  f = np.asarray(frames["force6d"])
  normal = np.linalg.norm(f[..., :3], axis=-1)[..., np.asarray(env.spec.acting_pads)]
  expect = (normal > 0.5).any(-1).astype(np.float32)
  np.testing.assert_array_equal(np.asarray(frames["contact"]), expect)
  assert expect.mean() > 0.1  # the controllers do touch things
