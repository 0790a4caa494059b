"""open_drawer: one jitted batch of scripted episodes (reset + every step inside one jit) reaches its sub-stages
with the documented shapes and no NaN (the generic checks of `scripted_checks`)."""
import os
import sys

import pytest

import envs_mjx
from envs_mjx import rollout

sys.path.insert(0, os.path.dirname(__file__))
from scripted_checks import *  # noqa: E402,F401,F403  (the generic tests, run on this module's `scripted`)


@pytest.fixture(scope="module")
def scripted():
  env = envs_mjx.make("open_drawer", render=False)
  states, frames = rollout.batched_episode(env, False, True)(rollout.episode_keys(0, 4))
  return env, states, frames
