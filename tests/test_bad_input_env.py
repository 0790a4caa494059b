"""Bad env configs and actions are never silently wrong (issue 14): a config outside its range is a ValueError
naming the field, the value and what is allowed, raised before the scene is built; actions that overflow hold the
last target and are flagged."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
from envs_mjx.env import HOME_ACTION
from envs_mjx.tactile import SensorConfig


@pytest.mark.parametrize("option, value, message", [
    ("timestep", 0.1, "timestep=0.1: expected a positive divisor of the 0.04 s control step"),
    ("timestep", 1.0, "timestep=1.0: expected a positive divisor"),
    ("timestep", -0.004, "timestep=-0.004: expected a positive divisor"),
    ("timestep", 0, "timestep=0: expected a positive divisor"),
    ("timestep", 0.003, "timestep=0.003: expected a positive divisor"),  # 13.3 substeps: not a whole number
    ("image_size", 0, r"image_size=0: expected an integer >= 1"),
    ("image_size", -1, r"image_size=-1: expected an integer >= 1"),
    ("image_size", 1.5, r"image_size=1.5: expected an integer >= 1"),
    ("horizon", 0, r"horizon=0: expected an integer >= 1 \(control steps\) or None"),
    ("horizon", -5, r"horizon=-5: expected an integer >= 1"),
    ("render", "yes", "render='yes': expected True or False"),
])
def test_env_config_out_of_range_is_a_clear_error(option, value, message):
    with pytest.raises(ValueError, match=message):
        envs_mjx.make("stamp", **{option: value})


def test_whole_substeps_are_accepted():
    assert envs_mjx.EnvConfig(timestep=0.002).substeps == 20
    assert envs_mjx.EnvConfig(timestep=0.04).substeps == 1
    assert envs_mjx.EnvConfig(horizon=None).horizon is None


def test_an_unknown_friction_cone_is_a_clear_error_and_a_known_one_reaches_the_model():
    from envs_mjx.scene import SceneBuilder
    with pytest.raises(ValueError, match=r"cone='elliptical': expected one of \('pyramidal', 'elliptic'\)"):
        SceneBuilder(cone="elliptical").xml()
    assert 'cone="elliptic"' in SceneBuilder(cone="elliptic").xml()


@pytest.mark.parametrize("option, value, message", [
    ("noise_std", -1.0, r"SensorConfig.noise_std=-1.0: expected a finite number >= 0"),
    ("noise_std", float("nan"), r"SensorConfig.noise_std=nan"),
    ("dropout", 1.5, r"SensorConfig.dropout=1.5: expected a probability in \[0, 1\]"),
    ("saturation", -3.0, r"SensorConfig.saturation=-3.0: expected a finite number >= 0"),
])
def test_sensor_config_out_of_range_is_a_clear_error(option, value, message):
    with pytest.raises(ValueError, match=message):
        SensorConfig(**{option: value})


def test_overflowing_actions_hold_the_last_target_and_are_flagged():
    """+-3e38 is finite, but the ramp from +3e38 to -3e38 overflows: the env holds the last target, so data.ctrl
    stays finite, and says so in info["nonfinite_action"]."""
    env = envs_mjx.make("pick_place", image_size=16)  # as tests/test_envs_core.py: one compile (persistent cache)
    step = jax.jit(env.step)
    s = jax.jit(env.reset)(jax.random.PRNGKey(0))
    flags = []
    for sign in (1.0, -1.0, 1.0, -1.0):
        s = step(s, jnp.full(14, sign * 3e38, jnp.float32))
        assert np.isfinite(np.asarray(s.data.ctrl)).all() and np.isfinite(np.asarray(s.data.qpos)).all()
        flags.append(bool(s.info["nonfinite_action"]))
    assert flags == [False, True, False, True]  # +3e38 again from the held +3e38 target is a finite ramp
    held = s.info["target"]
    s = step(s, jnp.asarray(HOME_ACTION))  # a sane action is taken again
    assert not bool(s.info["nonfinite_action"]) and not np.array_equal(s.info["target"], held)
