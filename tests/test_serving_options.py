"""The serving options of issue 16 (`config.Compute`): the fused expert equals the reference, weight-only int8
stays within its stated error, fewer Euler steps are the same sampler on a coarser grid, and the serve-time
param transform leaves a checkpoint's params as they are.

Tolerances (f32 on CPU, `sim_small` with random non-zero adaLN gates so every block contributes):
- fused vs reference: max |action difference| <= 1e-5 (float reassociation only: the one-pass LayerNorm
  statistics and one cast);
- int8 vs reference: max <= 0.05 and mean <= 0.01 in normalized action units (= units of the action std), on
  actions whose std is ~1.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atvla_jax import config, policy, quantize
from atvla_jax.bench.timing import random_obs
from atvla_jax.config import Compute
from atvla_jax.serving_params import serving_params

FUSED_TOL = 1e-5
INT8_MAX, INT8_MEAN = 0.05, 0.01
B = 4


@pytest.fixture(scope="module")
def model():
    cfg = config.get("sim_small", adaln_zero=False)  # non-zero gates: the blocks are not the identity
    params = policy.init(jax.random.key(3), cfg)
    obs = {k: (jax.tree.map(jnp.asarray, v)) for k, v in random_obs(cfg, B, 0).items()}
    cache = policy.slow_stream(params, obs, cfg)
    return cfg, params, obs, cache


def actions(model, compute=config.COMPUTE, cfg=None):
    base_cfg, params, obs, cache = model
    cfg = cfg or base_cfg
    params = serving_params(policy.cast_params(params, jnp.dtype(compute.dtype)), compute)
    out, _ = policy.fast_stream(params, cache, obs, jax.random.key(1), cfg, compute=compute)
    return np.asarray(out, np.float32)


def test_fused_expert_gives_the_reference_actions(model):
    ref, fused = actions(model), actions(model, Compute(fuse_expert=True))
    assert np.abs(ref).max() > 0.1  # a non-trivial chunk, so the bound below says something
    assert np.abs(fused - ref).max() <= FUSED_TOL


def test_fused_expert_in_bf16_stays_at_bf16_distance_from_the_bf16_reference(model):
    bf16 = Compute(dtype="bfloat16")
    ref, fused = actions(model, bf16), actions(model, dataclasses.replace(bf16, fuse_expert=True))
    assert np.abs(fused - ref).max() <= 0.05  # bf16 rounding differs (one cast instead of two), no more


def test_int8_weights_stay_within_the_stated_error_of_the_reference(model):
    ref, int8 = actions(model), actions(model, Compute(expert_weights="int8"))
    err = np.abs(int8 - ref)
    assert 0 < err.max() <= INT8_MAX and err.mean() <= INT8_MEAN  # > 0: the int8 weights were really used


def test_fused_and_int8_compose(model):
    int8 = actions(model, Compute(expert_weights="int8"))
    both = actions(model, Compute(expert_weights="int8", fuse_expert=True))
    assert np.abs(both - int8).max() <= FUSED_TOL


def test_fewer_euler_steps_are_the_config_sampler_with_fewer_steps(model):
    cfg = model[0]
    assert cfg.flow_steps == 5
    np.testing.assert_array_equal(actions(model, Compute(euler_steps=5)), actions(model))
    two = actions(model, Compute(euler_steps=2))
    np.testing.assert_allclose(two, actions(model, cfg=dataclasses.replace(cfg, flow_steps=2)), atol=1e-6)
    assert np.abs(two - actions(model)).max() > 1e-3  # a coarser grid is another sampler


def test_quantized_weight_reconstructs_within_half_a_step_and_keeps_zero_columns():
    w = np.random.default_rng(0).standard_normal((8, 3, 5)).astype(np.float32)
    w[:, 1, 2] = 0.0  # an all-zero output channel (adaLN-Zero style) must stay exactly zero
    q = quantize.quantize_weight(jnp.asarray(w), 1)
    assert q["w_q"].dtype == jnp.int8 and q["w_q"].shape == w.shape and q["scale"].shape == (3, 5)
    err = np.abs(np.asarray(quantize.dequantize(q)) - w)
    assert np.all(err <= np.asarray(q["scale"])[None] / 2 + 1e-7)
    assert np.all(np.asarray(quantize.dequantize(q))[:, 1, 2] == 0)
    assert np.abs(np.asarray(q["w_q"])).max() == 127  # the largest entry of each channel maps to +-127


def test_serving_params_leave_the_checkpoint_params_untouched_and_are_idempotent(model):
    params = model[1]
    compute = Compute(fuse_expert=True, expert_weights="int8")
    before = jax.tree.map(np.asarray, params)
    served = serving_params(params, compute)
    assert "modulation" in params["expert"]["blocks"][0] and "w" in params["expert"]["blocks"][0]["mlp"]["fc1"]
    jax.tree.map(np.testing.assert_array_equal, jax.tree.map(np.asarray, params), before)
    assert served["expert"]["block_modulation"].shape == (model[0].expert_layers, 9, model[0].expert_width)
    assert served["slow"] is params["slow"]
    again = serving_params(served, compute)
    jax.tree.map(np.testing.assert_array_equal, again, served)


def test_params_in_the_wrong_form_are_named(model):
    cfg, params, obs, cache = model
    with pytest.raises(ValueError, match="serving_params"):
        policy.fast_stream(params, cache, obs, jax.random.key(1), cfg, compute=Compute(expert_weights="int8"))
    fused = serving_params(params, Compute(fuse_expert=True))
    with pytest.raises(ValueError, match="fuse_expert=False"):
        policy.fast_stream(fused, cache, obs, jax.random.key(1), cfg)


def test_compute_refuses_serving_options_the_pallas_kernels_cannot_read():
    with pytest.raises(ValueError, match="pallas"):
        Compute(expert_dense="pallas", expert_weights="int8")
    with pytest.raises(ValueError, match="pallas"):
        Compute(expert_dense="pallas", fuse_expert=True)
    with pytest.raises(ValueError, match="expert_weights"):
        Compute(expert_weights="int4")
    with pytest.raises(ValueError, match="euler_steps"):
        Compute(euler_steps=-1)


def test_the_accuracy_measure_reports_each_option_against_the_references():
    from atvla_jax.bench import serving_accuracy as acc

    cfg = config.get("sim_small", adaln_zero=False, expert_layers=1, slow_layers=1, chunk=4)
    params = policy.init(jax.random.key(0), cfg)
    names = ("f32 fused", "f32 1 step")
    result = acc.measure(params, cfg, acc.random_batches(cfg, 4, 2), jax.random.key(1), acc.selected(names),
                         progress=False)
    rows = {r["option"]: r["vs"] for r in result["rows"]}
    assert result["n_obs"] == 4 and set(rows) == {"f32", "bf16", *names}
    assert rows["f32"]["f32"]["max"] == 0 and rows["f32 fused"]["f32"]["max"] <= FUSED_TOL
    assert rows["f32 1 step"]["f32"]["mean"] > 10 * rows["f32 fused"]["f32"]["mean"]
    assert rows["bf16"]["f32"]["max"] > 0  # bf16 is measured against f32, not against itself
    assert "f32 1 step" in acc.format_table(result)


def test_study_variants_name_the_serve_bench_flags_of_each_option():
    from atvla_jax.bench.fast_stream_study import serve_bench_args
    from atvla_jax.bench.serve_bench import compute_of, parse_args

    over = {"fuse_expert": True, "expert_weights": "int8", "euler_steps": 2}
    assert compute_of(parse_args(serve_bench_args(over, {}))) == Compute(**over)


def test_a_head_major_cache_gives_the_token_major_actions_exactly(model):
    """The slow stream's head-major SlowCache (laid out once, as the einsum attention reads it) holds the same
    numbers as the token-major one, and the fast stream reads it to the same actions."""
    from atvla_jax.slow_cache import HeadMajorCache, to_layout
    cfg, params, obs, cache = model
    head = policy.slow_stream(params, obs, cfg, compute=Compute(cache_layout="head_major"))
    assert isinstance(head, HeadMajorCache)
    assert head.keys.shape == (cfg.expert_layers, B, cfg.expert_kv_heads, cfg.expert_head_dim, cache.keys.shape[2])
    back = to_layout(head, "token_major")
    np.testing.assert_allclose(np.asarray(back.keys), np.asarray(cache.keys), rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(back.values), np.asarray(cache.values))  # the same einsum, permuted
    ref = actions(model)
    out, _ = policy.fast_stream(params, head, obs, jax.random.key(1), cfg, compute=Compute(cache_layout="head_major"))
    assert np.abs(np.asarray(out) - ref).max() <= 1e-5
    # a token-major cache turned head-major reads to the same actions too (the study's way in)
    out2, _ = policy.fast_stream(params, to_layout(cache, "head_major"), obs, jax.random.key(1), cfg)
    assert np.abs(np.asarray(out2) - ref).max() <= 1e-5


def test_a_head_major_cache_is_refused_where_it_cannot_be_read(model):
    from atvla_jax.observations import ObservationError
    from atvla_jax.slow_cache import to_layout
    cfg, params, obs, cache = model
    with pytest.raises(ValueError, match="cache_layout='head_major' is the einsum attention's layout"):
        Compute(cache_layout="head_major", expert_attention="dot_product")
    with pytest.raises(ValueError, match="cache_layout='nope': expected one of"):
        Compute(cache_layout="nope")
    head = to_layout(cache, "head_major")
    with pytest.raises(ValueError, match="a head-major SlowCache is read by the einsum attention, not 'dot_product'"):
        policy.fast_stream(params, head, obs, jax.random.key(1), cfg, compute=Compute(expert_attention="dot_product"))
    bad = head._replace(keys=head.keys.transpose(0, 1, 4, 2, 3))  # token-major keys in a head-major cache
    with pytest.raises(ObservationError, match=r"cache.keys: expected shape \[L=\d+, B=4, \d+, \d+, T\]"):
        policy.fast_stream(params, bad, obs, jax.random.key(1), cfg)


def test_the_accuracy_options_on_cpu_leave_out_cudnn_and_refuse_it_by_name():
    from atvla_jax.bench import serving_accuracy as acc

    assert "bf16 slow cudnn" not in acc.selected(None, "cpu") and "bf16 slow cudnn" in acc.selected(None, "gpu")
    assert set(acc.selected(["bf16 slow cudnn"], "gpu")) == {"f32", "bf16", "bf16 slow cudnn"}
    with pytest.raises(SystemExit, match="GPU only"):
        acc.selected(["bf16 slow cudnn"], "cpu")
    cfg = config.get("sim_small", adaln_zero=False, expert_layers=1, slow_layers=1, chunk=4)
    params = policy.init(jax.random.key(0), cfg)
    result = acc.measure(params, cfg, acc.random_batches(cfg, 2, 2), jax.random.key(1),
                         acc.selected(["bf16 slow dot_product"]), progress=False)
    rows = {r["option"]: r["vs"] for r in result["rows"]}
    # the slow stream's attention as one dot_product_attention call: bf16's rounding, not another model
    assert rows["bf16 slow dot_product"]["bf16"]["max"] <= 2 * rows["bf16"]["f32"]["max"] + 1e-3
