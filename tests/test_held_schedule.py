"""The held chunk schedule (train/evaluate.py, `EvalConfig.exec_steps_held`): `exec_steps` actions per chunk while
both grippers are free, `exec_steps_held` while one holds (its measured closure trails the command), the grip read
when a chunk is planned (`held_switch="plan"`) or at every tick ("tick"), on a toy env whose state is the last
action executed."""
import dataclasses
import os
import sys
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atvla_jax import config
from envs_mjx.env import GRIP_DIMS, State
from train import policy
from train.evaluate import EvalConfig, holding, make_rollout
from train.normalization import NormStats

sys.path.insert(0, os.path.dirname(__file__))
from tiny import TINY as TINY_OVERRIDES  # noqa: E402

TINY = config.get("sim_small", variant="Ex0", max_text_tokens=8, **TINY_OVERRIDES)  # chunks of 4
GRIP = np.asarray(GRIP_DIMS)


class ArmEnv:
    """The state is the last action executed; from step `hold_from` on, the grippers stop 0.5 short of their
    command (an object between the fingers). `hold_from` is a function of the reset key (per episode), or None: the
    first word of the reset key's data (`hold_keys`), so that every hold step runs the one compiled program."""

    horizon, stage_names, n_stages = 8, ("grasp",), 1

    def __init__(self, hold_from):
        self.hold_from, self.spec = hold_from, SimpleNamespace(name="pick_place", contact_stage=None)

    def _state(self, t, hold, state):
        s = TINY.image_size
        obs = {"images": jnp.full((3, s, s, 3), 0.5), "instruction": jnp.arange(1, 9, dtype=jnp.int32),
               "state": state, "contact": jnp.zeros(()), "privileged": jnp.zeros(8)}
        return State(data={"t": t, "hold": hold}, obs=obs, success=jnp.zeros(1, bool),
                     stage=jnp.zeros((), jnp.int32), params={}, task_state={}, reward=jnp.zeros(()),
                     done=jnp.zeros((), bool), info={"step": t})

    def reset(self, key):
        hold = jax.random.key_data(key)[0].astype(jnp.int32) if self.hold_from is None else self.hold_from(key)
        return self._state(jnp.zeros((), jnp.int32), hold, jnp.zeros(14))

    def step(self, state, action):
        t = state.data["t"] + 1
        short = jnp.where(t >= state.data["hold"], 0.5, 0.0)
        return self._state(t, state.data["hold"], action.at[GRIP].add(-short))


def hold_keys(hold_from: int, n: int = 2):
    """`n` keys whose data starts with `hold_from` (the reset keys of an ArmEnv without a `hold_from` function)."""
    return jax.random.wrap_key_data(jnp.asarray([[hold_from, 1 + i] for i in range(n)], jnp.uint32))


def _rollout(ecfg, hold_from, cfg=TINY, keys=None):
    """`hold_from`: the step from which every episode holds, or a function of the reset key; `keys` the policy's
    and the reset keys (default: two fixed policy keys, and `hold_keys(hold_from)` to reset)."""
    stats = NormStats(*(np.zeros(14, np.float32) if i % 2 == 0 else np.ones(14, np.float32) for i in range(4)))
    reset_keys = keys
    if callable(hold_from):
        env = ArmEnv(hold_from)
    elif keys is None:  # the hold step travels in the reset keys: one program for every hold step
        env, keys, reset_keys = ArmEnv(None), jax.random.split(jax.random.key(1), 2), hold_keys(hold_from)
    else:
        env = ArmEnv(lambda key: jnp.asarray(hold_from, jnp.int32))
    rollout = make_rollout(env, cfg, ecfg, stats, probe=lambda s: s.obs["state"])
    return rollout(policy.init_params(jax.random.key(0), cfg), keys, reset_keys, jnp.float32(1.0))


def test_holding_is_the_fingers_stopping_short_of_their_command():
    action = np.zeros(14, np.float32)
    action[GRIP] = [0.0, 1.0]
    state = action.copy()
    assert not bool(holding(jnp.asarray(state), jnp.asarray(action)))  # closed on nothing: measured = command
    state[GRIP[1]] = 0.6  # the right fingers stop at 0.6 of a full close
    assert bool(holding(jnp.asarray(state), jnp.asarray(action)))
    state[GRIP[1]] = 0.95  # within the gap: still closing or on nothing
    assert not bool(holding(jnp.asarray(state), jnp.asarray(action)))


def test_equal_budgets_are_the_fixed_schedule_exactly():
    """Free = holding = 2 runs the same actions as 2 per chunk (same keys, same chunks, same slow refreshes)."""
    fixed = _rollout(EvalConfig(episodes=2, batch=2, exec_steps=2), hold_from=3)
    held = _rollout(EvalConfig(episodes=2, batch=2, exec_steps=2, exec_steps_held=2), hold_from=3)
    np.testing.assert_array_equal(np.asarray(fixed[2]), np.asarray(held[2]))  # every executed action
    for k in ("slow_calls", "plans_per_step"):
        np.testing.assert_array_equal(np.asarray(fixed[1][k]), np.asarray(held[1][k]))
    np.testing.assert_allclose(np.asarray(held[1]["plans_per_step"]), 0.5)


@pytest.mark.parametrize("switch, hold_from, plans", [
    ("tick", 99, [0, 4]), ("tick", 0, [0, 1, 2, 3, 4, 5, 6, 7]), ("tick", 3, [0, 3, 4, 5, 6, 7]),
    # "plan": the chunk planned at 0 (grippers free) keeps its 4 whenever the hold starts
    ("plan", 99, [0, 4]), ("plan", 0, [0, 4, 5, 6, 7]), ("plan", 3, [0, 4, 5, 6, 7])])
def test_the_budget_follows_the_grip(switch, hold_from, plans):
    """4 actions per chunk while free, 1 while holding: a fresh chunk at the steps `plans` of 8."""
    ecfg = EvalConfig(episodes=2, batch=2, exec_steps=4, exec_steps_held=1, held_switch=switch)
    reached, diag, states = _rollout(ecfg, hold_from)
    np.testing.assert_allclose(np.asarray(diag["plans_per_step"]), len(plans) / 8)
    # within a chunk the actions differ step to step; a held chunk's first action is where a plan happened: the
    # executed sequence matches the fixed 4-per-chunk run exactly up to the first plan that one does not make
    fixed = _rollout(EvalConfig(episodes=2, batch=2, exec_steps=4), hold_from)[2]
    first_extra = next((p for p in plans if p % 4), 8)
    np.testing.assert_array_equal(np.asarray(states)[:, :first_extra], np.asarray(fixed)[:, :first_extra])
    if first_extra < 8:
        assert not np.array_equal(np.asarray(states)[:, first_extra], np.asarray(fixed)[:, first_extra])


def test_the_grip_is_read_every_gcd_of_the_budgets():
    """Chunks of 8, 8 actions free and 4 holding: a tick every 4 steps (the compute of 4 per chunk). Holding from
    step 3 on re-plans at step 4, the first tick that sees it (plans at 0 and 4 of 8); free, only at 0."""
    cfg = dataclasses.replace(TINY, chunk=8)
    ecfg = EvalConfig(episodes=2, batch=2, exec_steps=8, exec_steps_held=4, held_switch="tick")
    reached, diag, states = _rollout(ecfg, hold_from=3, cfg=cfg)
    np.testing.assert_allclose(np.asarray(diag["plans_per_step"]), 2 / 8)
    free = _rollout(ecfg, hold_from=99, cfg=cfg)
    np.testing.assert_allclose(np.asarray(free[1]["plans_per_step"]), 1 / 8)
    arm = np.setdiff1d(np.arange(14), GRIP)  # the grip dims also carry the env's 0.5 short of the command
    held_arm, free_arm = np.asarray(states)[..., arm], np.asarray(free[2])[..., arm]
    np.testing.assert_array_equal(held_arm[:, :4], free_arm[:, :4])  # one chunk until the tick at step 4
    assert not np.array_equal(held_arm[:, 4], free_arm[:, 4])


def test_an_episode_acts_the_same_alone_as_in_a_batch():
    """The streams run at a tick where any episode of the batch re-plans (one branch for the batch): an episode
    whose chunk is still in hand must keep it. A batch of episodes holding from steps 1, 3, 5, 7 or never runs each
    one's actions exactly as that episode alone."""
    holds = jnp.asarray([1, 3, 5, 7, 99], jnp.int32)
    keys = jax.random.split(jax.random.key(2), len(holds))
    hold_from = lambda key: holds[jnp.argmax(jnp.all(jax.random.key_data(keys) == jax.random.key_data(key), -1))]
    ecfg = EvalConfig(episodes=5, batch=5, exec_steps=4, exec_steps_held=1, held_switch="tick")
    _, diag, states = _rollout(ecfg, hold_from, keys=keys)
    for i in range(len(holds)):
        _, diag1, states1 = _rollout(ecfg, hold_from, keys=keys[i:i + 1])
        np.testing.assert_allclose(np.asarray(states)[i], np.asarray(states1)[0], rtol=0, atol=1e-6)
        np.testing.assert_array_equal(np.asarray(diag["plans_per_step"])[i], np.asarray(diag1["plans_per_step"])[0])
    assert len(set(np.asarray(diag["plans_per_step"]).tolist())) > 1  # the episodes did re-plan at different steps


def test_bad_held_budgets_are_refused():
    with pytest.raises(ValueError, match="exec_steps_held"):
        EvalConfig(exec_steps_held=0)
    with pytest.raises(ValueError, match="held_switch"):
        EvalConfig(exec_steps_held=2, held_switch="later")
    with pytest.raises(ValueError, match="two chunk schedules"):
        EvalConfig(exec_steps=1, temporal_ensemble=0.01, exec_steps_held=2)


@pytest.mark.parametrize("argv, held", [
    ([], 1),                                         # the default run: 16 free / re-plan every step while holding
    (["--exec-steps", "8"], 1),
    (["--exec-steps", "4"], 1),
    (["--exec-steps", "1"], None),                   # re-plan every step stays every step
    (["--exec-steps-held", "0"], None),              # off
    (["--exec-steps", "8", "--exec-steps-held", "2"], 2),
    (["--exec-steps", "1", "--temporal-ensemble", "0.01"], None),
])
def test_the_cli_default_schedule_is_16_free_1_held(argv, held):
    from train import main as cli
    args = cli.parse_args(argv)  # the default stage, all: nothing on disk is asked for
    assert args.exec_steps_held == held
    if not argv:
        assert (args.exec_steps, args.held_switch) == (16, "plan")


def test_averaging_noise_samples_narrows_the_chunk_and_one_sample_is_the_default():
    """`samples=K` executes the mean of K noise draws of each chunk: over 8 episodes (8 keys) the first executed
    action spreads less than one draw's; `samples=1` is the plain schedule exactly."""
    keys = jax.random.split(jax.random.key(5), 8)
    one = _rollout(EvalConfig(episodes=8, batch=8, exec_steps=4), 99, keys=keys)
    default = _rollout(EvalConfig(episodes=8, batch=8, exec_steps=4, samples=1), 99, keys=keys)
    np.testing.assert_array_equal(np.asarray(one[2]), np.asarray(default[2]))
    mean8 = _rollout(EvalConfig(episodes=8, batch=8, exec_steps=4, samples=8), 99, keys=keys)
    arm = np.setdiff1d(np.arange(14), GRIP)
    spread = lambda states: np.asarray(states)[:, 0, arm].std(0).mean()  # noqa: E731  (first action, across keys)
    assert spread(mean8[2]) < 0.6 * spread(one[2])  # ~1/sqrt(8) of it for independent draws
    with pytest.raises(ValueError, match="samples=0: expected an integer >= 1"):
        EvalConfig(samples=0)
