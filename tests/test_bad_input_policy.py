"""Bad model inputs are never silently wrong (issue 14): configs out of range are a ValueError naming the field;
bad values are flagged per sample under jit with a defined behaviour (NaN actions, or zeroed touch for a NaN
reading, never a NaN gate) and raise ObservationError from the Python entry points; masked targets cannot reach
the loss; one key gives one set of weights, jitted or not."""
import dataclasses
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.experimental import checkify

from atvla_jax import config, input_faults, policy
from atvla_jax.observations import ObservationError
from train import policy as train_policy

sys.path.insert(0, os.path.dirname(__file__))
from tiny import TINY  # noqa: E402

CFG = config.get("sim_small", variant="Ex3", **TINY)
B = 3


def make_obs(seed=0, batch=B):
    r = np.random.default_rng(seed)
    s = CFG.image_size
    return {"images": r.random((batch, CFG.n_cameras, s, s, 3), np.float32),
            "instruction": r.integers(1, CFG.vocab_size, (batch, CFG.max_text_tokens)).astype(np.int32),
            "state": r.standard_normal((batch, CFG.state_dim)).astype(np.float32),
            "tactile": {"force6d": (r.standard_normal((batch, *CFG.tactile_shape("force6d"))) * 5).astype(np.float32)}}


def poisoned(obs, path, index, value):
    out = jax.tree.map(np.copy, obs)
    node = out
    for name in path[:-1]:
        node = node[name]
    node[path[-1]][index] = value
    return out


@pytest.fixture(scope="module")
def params():
    return policy.init(jax.random.PRNGKey(0), CFG)


# ---- configs ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("field, value, message", [
    ("chunk", 0, r"chunk=0: expected an integer >= 1"),
    ("vocab_size", 0, r"vocab_size=0: expected an integer >= 1"),
    ("expert_width", 1.5, r"expert_width=1.5: expected an integer >= 1"),
    ("slow_layers", -1, r"slow_layers=-1: expected an integer >= 0"),
    ("gate_threshold", 5.0, r"gate_threshold=5.0: expected a probability in \(0, 1\)"),
    ("mlp_ratio", 0.0, r"mlp_ratio=0.0: expected a finite number > 0"),
    ("time_beta_a", float("nan"), r"time_beta_a=nan: expected a finite number > 0"),
    ("gate_loss_weight", -1.0, r"gate_loss_weight=-1.0: expected a finite number >= 0"),
    ("adaln_zero", "no", r"adaln_zero='no': expected True or False"),
    ("time_embed_dim", 15, r"time_embed_dim=15: expected an even number"),
])
def test_model_config_out_of_range_is_a_clear_error(field, value, message):
    with pytest.raises(ValueError, match=message):
        config.get("sim_small", **{field: value})


def test_set_overrides_name_the_bad_value():
    cfg = config.get("sim_small")
    with pytest.raises(ValueError, match="chunk expects an integer, got 'x'"):
        train_policy.with_overrides(cfg, ["chunk=x"])
    with pytest.raises(ValueError, match="adaln_zero expects true or false"):
        train_policy.with_overrides(cfg, ["adaln_zero=maybe"])  # used to read as False
    with pytest.raises(ValueError, match="expected FIELD=VALUE"):
        train_policy.with_overrides(cfg, ["chunk"])
    with pytest.raises(ValueError, match=r"model_config: unknown fields \['widht'\]"):
        train_policy.config_from_json({**train_policy.config_to_json(cfg), "widht": 3})


# ---- one key, one set of weights ------------------------------------------------------------------------------
def test_one_key_gives_one_set_of_weights_jitted_or_not():
    cfg = config.get("sim_small", variant="Ex3", **{**TINY, "aux_privileged": 1.0})
    eager = policy.init(jax.random.PRNGKey(3), cfg)
    jitted = train_policy.init_params(jax.random.PRNGKey(3), cfg)  # the trainer's init: jax.jit(policy.init)
    jax.tree.map(np.testing.assert_array_equal, eager, jitted)  # used to differ by up to 1.41 (numpy vs jax.random)
    shapes = jax.eval_shape(lambda k: policy.init(k, cfg), jax.random.PRNGKey(3))
    assert jax.tree.map(lambda s: s.shape, shapes) == jax.tree.map(jnp.shape, eager)


# ---- shapes and params, at trace time -------------------------------------------------------------------------
def test_batch_of_zero_is_a_clear_error(params):
    with pytest.raises(ObservationError, match=r"obs\['images'\]: batch size 0: expected at least 1 sample"):
        policy.policy_apply(params, make_obs(batch=0), jax.random.key(0), CFG)


def test_params_of_another_variant_are_a_clear_error(params):
    ex0 = {k: v for k, v in params.items() if k not in ("tactile_encoder", "tactile_gate")}
    with pytest.raises(ObservationError, match=r"params have no \['tactile_encoder', 'tactile_gate'\].*variant Ex3"):
        policy.policy_apply(ex0, make_obs(), jax.random.key(0), CFG)


# ---- values: flagged under jit, raised at the Python entry points ---------------------------------------------
BAD_VALUES = [  # (field path, index, value, the fault bit, the message)
    (("images",), (1, 0, 2, 3, 1), np.nan, input_faults.IMAGES, r"obs\['images'\]: sample 1 holds nan"),
    (("images",), (1, 0, 2, 3, 1), 255.0, input_faults.IMAGES, r"holds 255.0 .*allowed: finite pixels in \[0, 1\]"),
    (("instruction",), (1, 2), 512, input_faults.INSTRUCTION, r"holds 512 .*token ids in \[0, vocab_size=512\)"),
    (("instruction",), (1, 2), -1, input_faults.INSTRUCTION, r"holds -1 at \[2\]"),  # used to wrap to the last row
    (("state",), (1, 4), np.nan, input_faults.STATE, r"obs\['state'\]: sample 1 holds nan at \[4\]"),
    (("tactile", "force6d"), (1, 2, 0), np.inf, input_faults.TACTILE,
     r"obs\['tactile'\]\['force6d'\]: sample 1 holds inf"),
]


@pytest.mark.parametrize("path, index, value, bit, message", BAD_VALUES)
def test_bad_values_are_flagged_per_sample_with_a_defined_behaviour(params, path, index, value, bit, message):
    obs = make_obs()
    key = jax.random.key(1)
    clean, clean_prob = policy.policy_apply(params, obs, key, CFG)
    bad = poisoned(obs, path, index, value)
    actions, prob, code = policy.policy_apply(params, bad, key, CFG, return_faults=True)
    actions, prob, code = map(np.asarray, (actions, prob, code))
    assert code[0] == code[2] == 0 and code[1] & bit
    np.testing.assert_array_equal(actions[[0, 2]], np.asarray(clean)[[0, 2]])  # the other samples are untouched
    assert np.isfinite(prob).all()  # never a NaN gate
    if bit == input_faults.TACTILE:  # the fallback: the reading zeroed, as the eval's `zeros` touch mode
        zeroed, zeroed_prob = policy.policy_apply(params, poisoned(obs, path, (1,), 0.0), key, CFG)
        np.testing.assert_allclose(actions[1], np.asarray(zeroed)[1], atol=1e-6)
        np.testing.assert_allclose(prob[1], np.asarray(zeroed_prob)[1], atol=1e-6)
        assert np.isfinite(actions[1]).all()
    else:  # a faulty sample never gets a plausible action: NaN (the env then holds its last target)
        assert np.isnan(actions[1]).all()
    with pytest.raises(ObservationError, match=message):
        policy.policy_apply(params, bad, key, CFG)


def test_two_streams_raise_where_the_bad_field_enters(params):
    obs = make_obs()
    with pytest.raises(ObservationError, match=r"obs\['images'\]"):
        policy.slow_stream(params, poisoned(obs, ("images",), (0, 0, 0, 0, 0), np.nan), CFG)
    cache = policy.slow_stream(params, obs, CFG)
    assert np.asarray(cache.faults).tolist() == [0] * B
    with pytest.raises(ObservationError, match=r"obs\['tactile'\]\['force6d'\]: sample 2"):
        policy.fast_stream(params, cache, poisoned(obs, ("tactile", "force6d"), (2, 0, 0), np.nan),
                           jax.random.key(1), CFG)


def test_under_jit_faults_are_flags_and_checkify_turns_them_into_errors(params):
    obs = make_obs()
    cache = policy.slow_stream(params, obs, CFG)
    bad = poisoned(obs, ("state",), (0, 0), np.nan)
    act = jax.jit(lambda p, c, o, k: policy.fast_stream(p, c, o, k, CFG))  # no raise inside jit
    actions, prob = act(params, cache, {"state": bad["state"], "tactile": bad["tactile"]}, jax.random.key(1))
    assert np.isnan(np.asarray(actions)[0]).all() and np.isfinite(np.asarray(actions)[1:]).all()

    def faults_of(o):
        input_faults.check(input_faults.fast_faults(o, CFG))
        return o["state"]

    checked = checkify.checkify(jax.jit(faults_of))
    err, _ = checked({"state": obs["state"], "tactile": obs["tactile"]})
    err.throw()  # valid: nothing raised
    err, _ = checked({"state": bad["state"], "tactile": bad["tactile"]})
    with pytest.raises(checkify.JaxRuntimeError, match="input faults"):
        err.throw()
    assert input_faults.names(input_faults.IMAGES | input_faults.TACTILE) == ["images", "tactile"]


# ---- the loss -------------------------------------------------------------------------------------------------
def make_batch(seed=0):
    r = np.random.default_rng(seed)
    obs = make_obs(seed)
    mask = np.ones((B, CFG.chunk), np.float32)
    mask[0, -2:] = 0.0  # the episode ended two steps before the chunk did
    return {"slow": {"images": obs["images"], "instruction": obs["instruction"]},
            "fast": {"state": obs["state"], "tactile": obs["tactile"]},
            "actions": r.standard_normal((B, CFG.chunk, CFG.action_dim)).astype(np.float32),
            "action_mask": mask, "contact": np.array([0.0, 1.0, 0.0], np.float32)}


@pytest.fixture(scope="module")
def loss_and_grad():
    return jax.jit(jax.value_and_grad(lambda p, b, k: policy.loss(p, b, k, CFG), has_aux=True))


def test_a_nan_in_a_masked_target_slot_never_reaches_the_loss(params, loss_and_grad):
    batch = make_batch()
    (clean, _), _ = loss_and_grad(params, batch, jax.random.key(2))
    zero, nan = make_batch(), make_batch()
    zero["actions"][0, -1] = 0.0
    nan["actions"][0, -1] = np.nan  # mask 0 there
    (l_zero, _), _ = loss_and_grad(params, zero, jax.random.key(2))
    (l_nan, _), grads = loss_and_grad(params, nan, jax.random.key(2))
    assert np.isfinite(float(l_nan)) and float(l_nan) == float(l_zero)  # as if the slot held 0
    assert all(np.isfinite(np.asarray(g)).all() for g in jax.tree.leaves(grads))
    assert np.isfinite(float(clean))
    unmasked = make_batch()
    unmasked["actions"][1, 0, 0] = np.nan  # a real target slot: a fault
    (l_bad, _), _ = loss_and_grad(params, unmasked, jax.random.key(2))
    assert np.isnan(float(l_bad))


def test_contact_label_outside_0_1_is_refused(params, loss_and_grad):
    batch = make_batch()
    batch["contact"][1] = 5.0
    (total, _), _ = loss_and_grad(params, batch, jax.random.key(2))
    assert np.isnan(float(total))  # under jit: NaN, so training stops with train.loop.NonFiniteLoss
    with pytest.raises(ObservationError, match=r"batch\['contact'\]: sample 1 holds 5.0 .*labels in \[0, 1\]"):
        policy.loss(params, batch, jax.random.key(2), CFG)  # eager, concrete: raised before any compute
    batch = make_batch()
    batch["action_mask"][2, 0] = -1.0
    with pytest.raises(ObservationError, match=r"batch\['action_mask'\]: sample 2 holds -1.0"):
        policy.loss(params, batch, jax.random.key(2), CFG)


def test_a_checkpoint_config_that_the_model_cannot_run_is_refused():
    d = train_policy.config_to_json(CFG)
    with pytest.raises(ValueError, match=r"model_config: gate_threshold=5.0"):
        train_policy.config_from_json({**d, "gate_threshold": 5.0})
    assert train_policy.config_from_json(d) == dataclasses.replace(CFG)
