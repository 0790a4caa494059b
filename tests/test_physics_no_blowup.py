"""Physics sanity: a grasped pick_place object stays in the pads, and the simulator does not blow up.

Regression for pick_place seed 7, episode 3 (a bar). With the scene's stiff pad impedance the pad-bar contact
opened for a physics step during transport (control step ~35), the force-driven finger lunged millimetres into
the capsule and threw the bar out at 4-5 m/s; in free flight the thin capsule spun up (explicit Euler) and the
whole state went NaN at step 61. The bar now has the compliant pad impedance the cube had
(`pick_place.PAD_SOLIMP`, `COMPLIANT_PAD`): it is carried. The batch is the one `envs_mjx.generate` rolls (32 envs: the
blow-up depends on float-level detail, and a batch of one did not show it).
"""
import numpy as np

import envs_mjx
import envs_mjx.tasks as tasks_lib
from envs_mjx import rollout

HORIZON = 80  # past the grasp (~step 25) and the old ejection (~35) and blow-up (61), into the transport


def test_pick_place_objects_stay_in_the_grasp_and_finite():
  env = envs_mjx.make("pick_place", render=False, horizon=HORIZON)
  keys = rollout.episode_keys(7, 32, tasks_lib.task_id("pick_place"))
  states, frames = rollout.batched_episode(env, False, True)(keys)
  assert int(np.asarray(states.params["target"])[3]) == 2, "episode 3 of seed 7 is a bar episode"
  for k in ("state", "force6d", "privileged"):
    assert np.all(np.isfinite(np.asarray(frames[k]))), k
  assert np.all(np.isfinite(np.asarray(states.data.qvel)))
  grasped = np.asarray(states.success)[:, 0]
  assert grasped.all(), np.flatnonzero(~grasped)
  # still in the grasp at the end (both right pads pressing, pads 2 and 3 of force6d), or already placed
  normal = np.linalg.norm(np.asarray(frames["force6d"])[:, -1, 2:4, :3], axis=-1)
  held_or_placed = (normal > 0.5).all(-1) | np.asarray(states.success)[:, 1]
  assert held_or_placed.all(), {int(i): normal[i].round(2).tolist() for i in np.flatnonzero(~held_or_placed)}
