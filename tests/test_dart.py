"""DART demos (envs_mjx/dart.py): the executed offset's statistics and where it acts, the clean label recorded,
determinism under the reset key, bad settings refused. A stub env (no physics): the oracle commands a fixed
pose whose grip closes half-way through, and the env only carries its rng."""
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx.dart import POSITION_DIMS, ActionNoise, noisy_scripted_controller, offset, reach_fade
from envs_mjx.env import GRIP_DIMS
from envs_mjx.rollout import run_episode

TICKS = 4000


class _Oracle:
    """Commands pose 0.1 * [1..14]; both grips open (0) for the first half of an episode, closed (1) after."""

    def init(self, state):
        return {"t": jnp.zeros((), jnp.int32)}

    def act(self, c, state, touch):
        grip = (c["t"] >= TICKS // 2).astype(jnp.float32)
        action = (0.1 * jnp.arange(1, 15, dtype=jnp.float32)).at[jnp.asarray(GRIP_DIMS)].set(grip)
        return action, {"t": c["t"] + 1}

    def nominal_touch(self, c, state):
        return jnp.zeros((4, 6))


class _State(NamedTuple):
    info: dict
    obs: dict


class _StubEnv:
    controller = _Oracle()

    def reset(self, key):
        return _State(info={"rng": key}, obs={"tactile": {"force6d": jnp.zeros((4, 6))}})

    def step(self, state, action):
        return state


def _run(noise, key=0):
    ctl = noisy_scripted_controller(_StubEnv(), noise)
    _, frames = jax.jit(lambda k: run_episode(_StubEnv(), ctl, k, TICKS,
                                              lambda s, a, nxt, clean: {"executed": a, "clean": clean}))(
        jax.random.PRNGKey(key))
    return np.asarray(frames["executed"]), np.asarray(frames["clean"])


def test_the_offset_is_an_ou_process_on_the_positions_while_the_grips_are_open():
    noise = ActionNoise(sigma=0.02, rho=0.8)
    executed, clean = _run(noise)
    pose = [i for i in range(14) if i not in GRIP_DIMS]
    np.testing.assert_allclose(clean[:, pose], np.broadcast_to(0.1 * np.arange(1, 15)[pose], (TICKS, 12)), rtol=1e-6)
    assert (clean[: TICKS // 2, list(GRIP_DIMS)] == 0).all() and (clean[TICKS // 2:, list(GRIP_DIMS)] == 1).all()
    d = executed - clean
    other = [i for i in range(14) if i not in POSITION_DIMS]
    assert np.abs(d[:, other]).max() == 0  # orientation and grip are executed as commanded
    free, held = d[: TICKS // 2][:, list(POSITION_DIMS)], d[TICKS // 2:][:, list(POSITION_DIMS)]
    assert np.abs(held).max() == 0  # faded out while the grips are closed
    np.testing.assert_allclose(free.std(0), noise.sigma, rtol=0.2)  # stationary std (2,000 correlated draws)
    lag1 = np.mean([np.corrcoef(free[:-1, j], free[1:, j])[0, 1] for j in range(6)])
    assert abs(lag1 - noise.rho) < 0.05
    assert abs(np.corrcoef(free[:, 0], free[:, 3])[0, 1]) < 0.15  # independent per dim


def test_noise_depends_only_on_the_reset_key_and_zero_sigma_is_clean():
    a, _ = _run(ActionNoise(0.01, 0.9), key=3)
    b, _ = _run(ActionNoise(0.01, 0.9), key=3)
    c, _ = _run(ActionNoise(0.01, 0.9), key=4)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    executed, clean = _run(ActionNoise(0.0, 0.9))
    np.testing.assert_array_equal(executed, clean)


def test_offset_is_faded_by_each_arms_own_grip():
    n = jnp.arange(1.0, 7.0)  # left xyz 1, 2, 3; right xyz 4, 5, 6
    clean = jnp.zeros(14).at[GRIP_DIMS[0]].set(1.0).at[GRIP_DIMS[1]].set(0.25)
    o = np.asarray(offset(n, clean))
    np.testing.assert_allclose(o[list(POSITION_DIMS)], [0, 0, 0, 3.0, 3.75, 4.5])


@pytest.mark.parametrize("sigma, rho, match", [(-0.01, 0.9, "sigma"), (0.01, 1.0, "rho"), (0.01, -0.1, "rho"),
                                               (float("nan"), 0.9, "sigma")])
def test_bad_noise_settings_are_refused(sigma, rho, match):
    with pytest.raises(ValueError, match=match):
        noisy_scripted_controller(_StubEnv(), ActionNoise(sigma, rho))


def test_reach_fade_turns_each_arms_offset_off_near_its_target():
    """`reach_fade` (ActionNoise.near): whole beyond 2 near, gone within near, linear between; a one-arm task's target
    is the right arm's and its idle left arm keeps its offset."""
    near = 0.03
    target_l, target_r = jnp.array([0.1, 0.2, 0.3]), jnp.array([0.5, -0.2, 0.1])
    priv2 = jnp.concatenate([target_l, target_r, jnp.zeros(2)])
    clean = jnp.zeros(14)
    clean = clean.at[jnp.asarray(POSITION_DIMS[:3])].set(target_l + jnp.array([0.045, 0.0, 0.0]))  # 1.5 near: half
    clean = clean.at[jnp.asarray(POSITION_DIMS[3:])].set(target_r + jnp.array([0.0, 0.0, 0.01]))  # within near
    np.testing.assert_allclose(np.asarray(reach_fade(clean, priv2, near, two_arms=True)), [0.5, 0.0], atol=1e-6)
    far = clean.at[jnp.asarray(POSITION_DIMS[3:])].set(target_r + jnp.array([0.0, 0.1, 0.0]))  # beyond 2 near
    np.testing.assert_allclose(np.asarray(reach_fade(far, priv2, near, two_arms=True)), [0.5, 1.0], atol=1e-6)
    priv1 = jnp.concatenate([target_r, jnp.array([1.0, 0.0, 0.0, 0.0, 0.0])])  # one arm: [xyz, cos, sin, goal, 0]
    np.testing.assert_allclose(np.asarray(reach_fade(clean, priv1, near, two_arms=False)), [1.0, 0.0], atol=1e-6)
    n = jnp.ones(6)
    o = np.asarray(offset(n, clean, reach_fade(clean, priv2, near, two_arms=True)))
    np.testing.assert_allclose(o[list(POSITION_DIMS)], [0.5, 0.5, 0.5, 0, 0, 0], atol=1e-6)
    with pytest.raises(ValueError, match="near"):
        ActionNoise(0.01, 0.9, -0.01).check()
