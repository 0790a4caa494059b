"""The checks every task's scripted episodes must pass (not a test module by name: the per-task files
`test_envs_<task>.py` import these tests, so each task's one compiled batch of episodes serves its generic checks
and its own regressions in one process). Each importing module defines the module-scoped fixture `scripted` ->
(env, final states, frames `[n, T, ...]`) of `rollout.batched_episode`-style recorded episodes."""
import numpy as np


def test_rollout_shapes_and_no_nan(scripted):
  env, states, frames = scripted
  n, t = np.asarray(states.success).shape[0], env.horizon
  assert frames["state"].shape == (n, t, 14)
  assert frames["action"].shape == (n, t, 14)
  assert frames["force6d"].shape == (n, t, 4, 6)
  assert frames["marker2d"].shape == (n, t, 4, 63, 2)
  assert frames["vt_image"].shape == (n, t, 4, 16, 16, 3)
  assert frames["success"].shape == (n, t, env.n_stages)
  for k in ("state", "action", "force6d", "marker2d", "contact"):
    assert np.all(np.isfinite(np.asarray(frames[k]))), k
  assert np.all(np.isfinite(np.asarray(states.data.qpos)))


def test_scripted_controller_reaches_every_sub_stage(scripted):
  env, states, _ = scripted
  rates = np.asarray(states.success).mean(0)
  assert np.all(rates >= 0.75), dict(zip(env.stage_names, rates))


def test_stages_are_ordered_and_sticky(scripted):
  _, _, frames = scripted
  succ = np.asarray(frames["success"])
  assert np.all(np.diff(succ.astype(int), axis=1) >= 0)  # never un-done
  assert np.all(succ[..., 1:] <= succ[..., :-1])  # stage k only after k - 1
  np.testing.assert_array_equal(np.asarray(frames["stage"]), succ.sum(-1))


def test_contact_label_follows_the_acting_pads(scripted):
  env, _, frames = scripted
  f = np.asarray(frames["force6d"])
  normal = np.linalg.norm(f[..., :3], axis=-1)[..., np.asarray(env.spec.acting_pads)]
  expect = (normal > 0.5).any(-1).astype(np.float32)
  np.testing.assert_array_equal(np.asarray(frames["contact"]), expect)
  assert expect.mean() > 0.1  # the controllers do touch things
