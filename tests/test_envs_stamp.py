"""stamp: one jitted batch of scripted episodes serves the generic checks of `scripted_checks` (shapes, no NaN,
sub-stages, the contact label) and the press regression below.

The batch is the ten episodes the oracle failed on the stiff pyramidal handle in the 256 episodes of seed 0
(`docs/data/learn/physics/stamp_oracle_seed0_256ep_stiff_cpu.json`), the regression for stamp's handle (physics
revision 1: the elliptic friction cone and compliant handle pads). Rolled out together as one batch of ten on the
old physics, episode 60 never pressed the pad (peak 0 N, stamp stage failed) and episode 156 spiked to 13.6 N, above
F_MAX = 10.5 N, after its dwell; on the revised physics every one is stamped and placed with its peak at 6.8-7.0 N
(docs/sim.md, "An elliptic friction cone").
"""
import os
import sys

import numpy as np
import pytest

import envs_mjx
import envs_mjx.tasks as tasks_lib
from envs_mjx import rollout
from envs_mjx.tasks import stamp

sys.path.insert(0, os.path.dirname(__file__))
from scripted_checks import *  # noqa: E402,F401,F403  (the generic tests, run on this module's `scripted`)

STIFF_FAILURES = [60, 62, 82, 145, 146, 156, 168, 192, 213, 218]


@pytest.fixture(scope="module")
def scripted():
  env = envs_mjx.make("stamp", render=False)
  keys = rollout.episode_keys(0, 256, tasks_lib.task_id("stamp"))[np.array(STIFF_FAILURES)]
  states, frames = rollout.batched_episode(env, False, True)(keys)
  return env, states, frames


def test_the_stamp_oracle_presses_in_the_band_without_a_spike(scripted):
  env, states, frames = scripted
  assert env.mj_model.opt.cone == 1, "stamp's scene uses the elliptic friction cone (mjtCone 1)"
  assert np.all(np.isfinite(np.asarray(frames["force6d"])))
  success = np.asarray(states.success)
  assert success.all(), {e: success[i].astype(int).tolist() for i, e in enumerate(STIFF_FAILURES)
                         if not success[i].all()}
  peak = np.asarray(states.task_state["peak"])
  assert np.all((peak >= stamp.F_LO) & (peak <= stamp.F_MAX)), dict(zip(STIFF_FAILURES, peak.round(2).tolist()))
