"""train.handover: the scripted oracle drives the reach up to a distance from the named object, then hands over."""
import jax
import numpy as np
import pytest

import envs_mjx
from train.contact_phase import scripted_until
from train.handover import HandoverStart


def test_handover_stops_the_oracle_within_the_distance_and_starts_a_fresh_episode():
    """One program (one compile of the oracle's loop per start): a 6 cm handover and one beyond the reset."""
    env = envs_mjx.make("pick_place", render=False)
    near, beyond = HandoverStart(env, "pick_place", 0.06), HandoverStart(env, "pick_place", 5.0)

    def one(key):
        state0 = env.reset(key)
        s, steps = scripted_until(env, state0, near.handed_over, near.max_steps)  # what near.reset runs
        b, b_steps = scripted_until(env, state0, beyond.handed_over, beyond.max_steps)
        return {"far": near.distance(state0), "d": near.distance(s), "steps": steps, "stage": s.stage,
                "done": s.done, "step": s.info["step"], "b_steps": b_steps, "b_qpos": b.data.qpos,
                "qpos0": state0.data.qpos}
    r = jax.device_get(jax.jit(jax.vmap(one))(jax.random.split(jax.random.PRNGKey(3), 3)))
    assert np.all(r["far"] > 0.06)  # the reset is farther than the handover: the oracle has to drive
    assert np.all(r["steps"] > 0) and np.all(r["steps"] < env.horizon)
    assert np.all(r["d"] < 0.06) and np.all(r["stage"] == 0)  # inside 6 cm, before its own grasp
    assert not np.any(r["done"]) and np.all(r["step"] == 0)  # a fresh episode: the policy gets the whole horizon
    assert np.all(r["b_steps"] == 0)  # beyond the reset's distance: handed over at the reset itself
    np.testing.assert_array_equal(r["b_qpos"], r["qpos0"])


def test_bad_handover_is_a_clear_error():
    with pytest.raises(ValueError, match="distance_m"):
        HandoverStart(envs_mjx.make("pick_place", render=False), "pick_place", 0.0)
    with pytest.raises(ValueError, match="max_steps"):
        HandoverStart(envs_mjx.make("pick_place", render=False), "pick_place", None)
    with pytest.raises(ValueError, match="two-arm"):
        HandoverStart(envs_mjx.make("wipe_vase", render=False), "wipe_vase", 0.05)


def test_off_path_handover_starts_the_policy_beside_the_oracle_path():
    """`shift_m`: the env executes the oracle's command moved sideways, so the handover is that far off its path."""
    env = envs_mjx.make("pick_place", render=False)
    on, off = HandoverStart(env, "pick_place", 0.10), HandoverStart(env, "pick_place", 0.10, shift_m=0.03)

    def one(key):
        s_on, _ = on.run(key)
        s_off, _ = off.run(key)
        return {"on": on.lateral(s_on), "off": off.lateral(s_off), "d_off": off.distance(s_off),
                "shift": jax.numpy.linalg.norm(off.executed_offset(env.reset(key)))}
    r = jax.device_get(jax.jit(jax.vmap(one))(jax.random.split(jax.random.PRNGKey(3), 4)))
    assert on.executed_offset(env.reset(jax.random.PRNGKey(0))) is None  # no shift: the oracle's own commands
    np.testing.assert_allclose(r["shift"], 0.03, rtol=1e-5)
    assert np.all(r["on"] < 0.005)  # on the path: centred over the object
    assert np.median(r["off"]) > 0.025 and np.all(r["off"] < 0.035)  # ~3 cm beside it
    assert np.all(r["d_off"] < 0.10)  # still handed over within the distance


def test_bad_shift_is_a_clear_error():
    with pytest.raises(ValueError, match="shift_m"):
        HandoverStart(envs_mjx.make("pick_place", render=False), "pick_place", 0.10, shift_m=-0.01)


def test_the_probe_reads_the_object_at_the_handover():
    """`handover_readout`: the shipped checkpoint's privileged probe, on the slow stream of the handed-over state,
    locates the named object to within a few cm (its held-out error is ~3 cm)."""
    from train.handover import handover_readout
    from train.trainer import load_policy
    lp = load_policy("checkpoints/vanilla_sim_small")
    env = envs_mjx.make("pick_place", image_size=lp.cfg.image_size)
    r = handover_readout(lp, HandoverStart(env, "pick_place", 0.10), jax.random.split(jax.random.PRNGKey(5), 3))
    assert r["object_mm"].shape == (3,) and np.all(np.isfinite(r["object_mm"]))
    assert np.median(r["object_mm"]) < 60.0  # a broken normalization or probe reads metres off (chance ~150 mm)
