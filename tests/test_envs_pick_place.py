"""pick_place: one jitted batch of scripted episodes serves the generic checks of `scripted_checks` (shapes, no NaN,
sub-stages, the contact label), the grasp regression and the privileged-target checks below.

The batch is the one `envs_mjx.generate` rolls for seed 7 (32 envs), the regression for seed 7, episode 3 (a bar).
With the scene's stiff pad impedance the pad-bar contact opened for a physics step during transport (control step
~35), the force-driven finger lunged millimetres into the capsule and threw the bar out at 4-5 m/s; in free flight
the thin capsule spun up (explicit Euler) and the whole state went NaN at step 61. The bar now has the compliant pad
impedance the cube had (`pick_place.PAD_SOLIMP`, `COMPLIANT_PAD`): it is carried. The blow-up depends on float-level
detail, and a batch of one did not show it, hence the whole batch.

`obs["privileged"]` is the target pose the scripted controller reads, for the perception diagnostic; each frame also
records the target body's position (xpos by name) and the episode's parameters to check it against.
"""
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
import envs_mjx.tasks as tasks_lib
from envs_mjx import rollout
from envs_mjx.task import PRIVILEGED_DIM
from envs_mjx.tasks import pick_place

sys.path.insert(0, os.path.dirname(__file__))
from scripted_checks import *  # noqa: E402,F401,F403  (the generic tests, run on this module's `scripted`)

N_ENVS = 32
GRASP_WINDOW = 80  # control steps: past the grasp (~step 25) and the old ejection (~35) and blow-up (61)
LIFT_BY = 60  # control steps: enough for the scripted reach, grasp and lift (~45), not the place


@pytest.fixture(scope="module")
def scripted():
  env = envs_mjx.make("pick_place", render=False)
  bodies = jnp.array([env.h.body(o) for o in pick_place.OBJECTS])

  def record(state, action):
    p = state.params
    return {**rollout.record_frame(state, action), "target_xpos": state.data.xpos[bodies[p["target"]]],
            "target": p["target"], "obj_xy": p["obj_xy"], "plate_xy": p["plate_xy"], "plate": p["plate"]}

  keys = rollout.episode_keys(7, N_ENVS, tasks_lib.task_id("pick_place"))
  states, frames = jax.jit(jax.vmap(lambda k: rollout.episode(env, k, record=record)))(keys)
  return env, states, jax.tree.map(np.asarray, frames)


def test_pick_place_objects_stay_in_the_grasp_and_finite(scripted):
  _, states, frames = scripted
  assert int(frames["target"][3, 0]) == 2, "episode 3 of seed 7 is a bar episode"
  for k in ("state", "force6d", "privileged"):
    assert np.all(np.isfinite(frames[k])), k
  assert np.all(np.isfinite(np.asarray(states.data.qvel)))
  last = GRASP_WINDOW - 1
  grasped = frames["success"][:, last, 0]
  assert grasped.all(), np.flatnonzero(~grasped)
  # still in the grasp at the window's end (both right pads pressing, pads 2 and 3 of force6d), or already placed
  normal = np.linalg.norm(frames["force6d"][:, last, 2:4, :3], axis=-1)
  held_or_placed = (normal > 0.5).all(-1) | frames["success"][:, last, 1]
  assert held_or_placed.all(), {int(i): normal[i].round(2).tolist() for i in np.flatnonzero(~held_or_placed)}


def test_at_reset_the_privileged_target_is_the_target_body(scripted):
  _, _, frames = scripted
  priv = frames["privileged"][:, 0]  # frame 0 = the observation of reset
  assert priv.shape == (N_ENVS, PRIVILEGED_DIM) and priv.dtype == np.float32
  np.testing.assert_allclose(priv[:, :3], frames["target_xpos"][:, 0], atol=1e-6)
  # ... which is where the episode's parameters put it, resting on the table
  tgt = frames["target"][:, 0]
  np.testing.assert_allclose(priv[:, :2], frames["obj_xy"][np.arange(N_ENVS), 0, tgt], atol=2e-3)
  np.testing.assert_allclose(priv[:, 2], pick_place.REST_Z[tgt], atol=2e-3)
  np.testing.assert_allclose(priv[:, 3] ** 2 + priv[:, 4] ** 2, 1.0, atol=1e-5)  # (cos, sin) of a yaw
  plate = frames["plate_xy"][np.arange(N_ENVS), 0, frames["plate"][:, 0]]
  np.testing.assert_allclose(priv[:, 5:7], plate, atol=1e-6)
  np.testing.assert_array_equal(priv[:, 7], 0.0)


def test_the_privileged_vector_changes_across_reset_keys(scripted):
  priv = scripted[2]["privileged"][:, 0]
  assert np.abs(priv[0] - priv[1]).max() > 1e-2


def test_the_privileged_target_moves_with_the_grasped_object(scripted):
  frames = scripted[2]
  priv = frames["privileged"][:, :LIFT_BY]
  grasped = frames["success"][:, :LIFT_BY, 0]
  np.testing.assert_allclose(frames["privileged"][..., :3], frames["target_xpos"], atol=1e-6)  # every frame
  assert grasped[:, -1].all(), "the scripted controller should have grasped and lifted within LIFT_BY"
  # while held, the vector rises with the object (a fast env has already set it down again)
  lift = np.where(grasped, priv[..., 2] - priv[:, :1, 2], 0.0).max(1)
  assert np.all(lift > 0.08), lift
  # the grasp yaw and the plate stay put while the object travels
  np.testing.assert_allclose(frames["privileged"][:, -1, 3:], priv[:, 0, 3:], atol=1e-6)
