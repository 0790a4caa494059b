"""The slow stream's FP8 GEMMs (`Compute(slow_gemm="fp8")`, `atvla_jax/fp8.py`, issue 16): e4m3 weights and
activations with per-tensor power-of-two scales stay within e4m3's rounding of the reference, on the CPU (the same
dot of e4m3 operands that XLA:GPU runs as cuBLASLt FP8 GEMMs), and every dense layer of the slow blocks is such a dot.

Tolerances (CPU, `sim_small` with a 1-block vision tower and non-zero adaLN gates, 4 random observations; measured on
3 observation seeds in f32 and bf16, 2026-12-23; unchanged by the direct e4m3 dot of 2026-12-24):
- the SlowCache's keys and values: mean |fp8 - reference| / mean |reference| <= 0.2 (measured 0.074-0.078: e4m3 has 3
  mantissa bits, so each operand carries ~3% rms rounding; bf16's own is ~0.01);
- the actions sampled from it on the same noise, in normalized action units (std ~1): max <= 0.04, mean <= 0.01
  (measured max 0.009-0.013, mean 0.0028-0.0033).
`Compute(slow_gemm="fp8_static")` (the LayerNorm-fed layers' activation scales from the norm's bound, made once) is
held to the same tolerances: measured 2026-12-24 within 0.0005 of the dynamic scales' figures on every seed and dtype.
`Compute(slow_gemm="fp8_bounded")` (all four dense layers' activation scales made once, from bounds of their inputs) is
held to them too: measured on the same 3 seeds, cache 0.069-0.078 (within 0.001 of fp8_static's, measured alongside,
on every seed and dtype), actions max 0.009-0.012, mean 0.0027-0.0034; its cache against fp8_static's differs by
0.025-0.028 (f32) and 0.032-0.035 (bf16) mean relative: the o and fc2 inputs' e4m3 rounding at other scales.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atvla_jax import config, fp8, policy
from atvla_jax.bench.timing import random_obs
from atvla_jax.config import Compute
from atvla_jax.serving_params import serving_params
from atvla_jax.slow_stream import slow_stream

CACHE_REL_MEAN = 0.2
ACTIONS_MAX, ACTIONS_MEAN = 0.04, 0.01


@pytest.fixture(scope="module")
def model():
    cfg = config.get("sim_small", adaln_zero=False, vit_layers=1, vit_width=64, vit_heads=2)  # both stacks
    params = policy.init(jax.random.key(3), cfg)
    obs = jax.tree.map(jnp.asarray, random_obs(cfg, 4, 0))
    return cfg, params, obs


def cache_and_actions(model, compute):
    cfg, params, obs = model
    served = serving_params(policy.cast_params(params, jnp.dtype(compute.dtype)), compute)
    cache = policy.slow_stream(served, obs, cfg, compute=compute)
    fast = dataclasses.replace(compute, slow_gemm="native")  # the fast stream reads no slow weights
    actions, _ = policy.fast_stream(served, cache, obs, jax.random.key(1), cfg, compute=fast)
    return [np.asarray(x, np.float32) for x in (cache.keys, cache.values, actions)]


FP8_FORMS = ["fp8", "fp8_static", "fp8_bounded"]


@pytest.mark.parametrize("slow_gemm", FP8_FORMS)
@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_fp8_slow_stream_stays_within_e4m3_rounding_of_the_reference(model, dtype, slow_gemm):
    *ref_kv, ref = cache_and_actions(model, Compute(dtype=dtype))
    *kv, out = cache_and_actions(model, Compute(dtype=dtype, slow_gemm=slow_gemm))
    rel = [np.abs(a - b).mean() / np.abs(b).mean() for a, b in zip(kv, ref_kv)]
    assert 0.03 < min(rel) and max(rel) <= CACHE_REL_MEAN  # > 0.03: e4m3's rounding was really applied
    err = np.abs(out - ref)
    assert err.max() <= ACTIONS_MAX and err.mean() <= ACTIONS_MEAN


@pytest.mark.parametrize("slow_gemm", FP8_FORMS)
def test_every_slow_block_dense_layer_is_a_dot_of_e4m3_operands(model, slow_gemm):
    # the form XLA:GPU gives cuBLASLt's FP8 GEMM (the dequantize-then-dot form was not rewritten on an H200: it wrote a
    # bf16 copy of every weight on every call, docs/performance.md); 4 dense layers per block of both stacks
    cfg, params, obs = model
    compute = Compute(slow_gemm=slow_gemm)
    served = serving_params(params, compute)
    text = policy.slow_stream_jit.lower(served, obs, cfg=cfg, compute=compute).as_text()
    dots = [line for line in text.splitlines() if "stablehlo.dot_general" in line]
    e4m3 = [line for line in dots if line.count("f8E4M3FN>") >= 2]  # both operands e4m3
    assert len(e4m3) == len(fp8.BLOCK_DENSES) * (cfg.vit_layers + cfg.slow_layers), (len(e4m3), len(dots))


def test_layer_norm_bound_holds_and_is_reached():
    from atvla_jax.layers import layer_norm

    rng = np.random.default_rng(1)
    width = 64
    norm = {"scale": jnp.asarray(rng.uniform(-2, 2, width), jnp.float32),
            "bias": jnp.asarray(rng.uniform(-0.5, 0.5, width), jnp.float32)}
    bound = float(fp8.layer_norm_bound(norm, width))
    x = rng.standard_normal((256, width)).astype(np.float32) * 10.0 ** rng.uniform(-2, 2, (256, 1))
    assert np.abs(np.asarray(layer_norm(norm, jnp.asarray(x)))).max() <= bound
    # the bound is tight: one feature apart from all the others puts sqrt(width - 1) on it
    i = int(np.argmax(np.sqrt(width - 1) * np.abs(np.asarray(norm["scale"])) + np.abs(np.asarray(norm["bias"]))))
    spike = np.zeros((1, width), np.float32)
    spike[0, i] = np.sign(float(norm["scale"][i]) * float(norm["bias"][i]) or 1.0) * 100.0
    y = np.abs(np.asarray(layer_norm(norm, jnp.asarray(spike)))).max()
    assert y > 0.999 * bound
    assert float(fp8.layer_norm_bound({}, width)) == pytest.approx(np.sqrt(width - 1))


def test_fp8_static_scales_only_the_layer_norm_fed_layers(model):
    cfg, params, _ = model
    served = serving_params(params, Compute(slow_gemm="fp8_static"))
    for block in served["slow"]["backbone"] + served["slow"]["vision"]["vit"]:
        for sub, name, norm in fp8.LN_FED:
            layer = block[sub][name]
            expected = fp8.pow2_scale(fp8.layer_norm_bound(block[norm], layer["w_f8"].shape[-1]))
            assert float(layer["x_scale"]) == float(expected)
        assert not fp8.is_static(block["attn"]["o"]) and not fp8.is_static(block["mlp"]["fc2"])  # their inputs: dynamic
    # one form to the other and back: the scales come and go, the e4m3 weights stay
    dynamic = serving_params(served, Compute(slow_gemm="fp8"))
    assert not fp8.is_static(dynamic["slow"]["backbone"][0]["attn"]["qkv"])
    jax.tree.map(np.testing.assert_array_equal, serving_params(dynamic, Compute(slow_gemm="fp8_static")), served)


def test_fp8_bounded_scales_every_dense_layer_from_its_input_bound(model):
    cfg, params, _ = model
    bounded = serving_params(params, Compute(slow_gemm="fp8_bounded"))
    static = serving_params(params, Compute(slow_gemm="fp8_static"))
    for block, static_block in zip(bounded["slow"]["backbone"] + bounded["slow"]["vision"]["vit"],
                                   static["slow"]["backbone"] + static["slow"]["vision"]["vit"]):
        bounds = fp8.block_input_bounds(block)
        for sub, name, _ in fp8.BLOCK_DENSES:
            assert float(block[sub][name]["x_scale"]) == float(fp8.pow2_scale(jnp.max(bounds[sub, name])))
        for sub, name, _ in fp8.LN_FED:  # the LayerNorm-fed layers' scales are fp8_static's
            assert float(block[sub][name]["x_scale"]) == float(static_block[sub][name]["x_scale"])
    # one form to the other and back: the scales come and go, the e4m3 weights stay; each form is idempotent
    jax.tree.map(np.testing.assert_array_equal, serving_params(bounded, Compute(slow_gemm="fp8_static")), static)
    jax.tree.map(np.testing.assert_array_equal, serving_params(static, Compute(slow_gemm="fp8_bounded")), bounded)
    jax.tree.map(np.testing.assert_array_equal, serving_params(bounded, Compute(slow_gemm="fp8_bounded")), bounded)


@pytest.mark.parametrize("approximate", [True, False])
def test_gelu_is_no_larger_than_its_input(approximate):
    # fc2's input bound (`fp8.block_input_bounds`) is fc1's: |gelu(h)| <= |h| for every h, and gelu(h) in (-0.171, 0]
    # for h < 0 (its minimum: -0.16997 exact, -0.17004 in the tanh form, which `layers.mlp` uses)
    h = np.concatenate([np.linspace(-60, 60, 200_001), -np.logspace(-30, 30, 601), np.logspace(-30, 30, 601)])
    y = np.asarray(jax.nn.gelu(jnp.asarray(h, jnp.float32), approximate=approximate), np.float64)
    h = np.asarray(jnp.asarray(h, jnp.float32), np.float64)
    assert np.all(np.abs(y) <= np.abs(h))
    assert np.all((y[h < 0] <= 0) & (y[h < 0] > -0.171))


def gqa_model():
    """`model`'s config with grouped KV heads in the backbone (2 query heads per KV head), its weights random but the
    last KV head's values zero: their query heads' bound is then 0, and one laid out for the wrong query heads fails
    (the bounds are loose, but not against 0)."""
    cfg = config.get("sim_small", adaln_zero=False, vit_layers=1, vit_width=64, vit_heads=2, slow_kv_heads=2)
    params = policy.init(jax.random.key(3), cfg)
    last_v = cfg.slow_heads + 2 * cfg.slow_kv_heads - 1  # the fused heads' index of the last KV head's values
    for block in params["slow"]["backbone"]:
        block["attn"]["qkv"]["w"] = block["attn"]["qkv"]["w"].at[:, last_v].set(0.0)
    return cfg, params, jax.tree.map(jnp.asarray, random_obs(cfg, 8, 5))


def recorded_inputs(monkeypatch, served: dict, obs: dict, cfg, compute) -> dict:
    """(block, sub-layer, dense layer) -> the largest |x| per feature `[K]` (numpy f32) that the slow stream, run on
    `obs` op by op, passes each FP8 dense layer of its blocks (block: its index in backbone + vision tower)."""
    blocks = served["slow"]["backbone"] + served["slow"]["vision"]["vit"]
    names = {id(block[sub][name]): (i, sub, name)
             for i, block in enumerate(blocks) for sub, name, _ in fp8.BLOCK_DENSES}
    seen, dense = {}, fp8.dense

    def recording_dense(layer, x, in_axes=1):
        amax = np.abs(np.asarray(x, np.float32)).reshape(-1, x.shape[-1]).max(0)
        key = names[id(layer)]
        seen[key] = np.maximum(seen.get(key, 0), amax)
        return dense(layer, x, in_axes)

    monkeypatch.setattr(fp8, "dense", recording_dense)
    slow_stream(served, obs, cfg, compute=compute)  # not jitted: every layer's input is a concrete array
    monkeypatch.undo()
    assert len(seen) == len(names)
    return seen


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_fp8_bounded_scales_bound_every_dense_layers_input(monkeypatch, dtype):
    # the scales are made from bounds, not from data: on random observations no input of any of the four dense layers
    # of any block passes its layer's bound (per feature, so o's bound is laid out over the query heads as the
    # attention lays out its output) or its scale's range (scale * 448: never clipped); up to the compute dtype's own
    # rounding of the activations (half a step, bf16: 2^-8 relative)
    cfg, params, obs = gqa_model()
    compute = Compute(dtype=dtype, slow_gemm="fp8_bounded")
    served = serving_params(policy.cast_params(params, jnp.dtype(dtype)), compute)
    seen = recorded_inputs(monkeypatch, served, obs, cfg, compute)
    blocks = served["slow"]["backbone"] + served["slow"]["vision"]["vit"]
    rounding = 1 + float(jnp.finfo(jnp.dtype(dtype)).eps)
    for (i, sub, name), amax in seen.items():
        layer = blocks[i][sub][name]
        bound = np.asarray(fp8.block_input_bounds(blocks[i])[sub, name])
        assert np.all(amax <= bound * rounding), (i, sub, name)
        assert amax.max() <= float(layer["x_scale"]) * fp8.E4M3_MAX, (i, sub, name)


def test_e4m3_round_trip_is_within_half_a_mantissa_step():
    rng = np.random.default_rng(0)
    w = (rng.standard_normal((64, 3, 16)) * 10.0 ** rng.uniform(-3, 1, (64, 3, 16))).astype(np.float32)
    layer = fp8.quantize_weight(jnp.asarray(w), 1)
    scale = float(layer["scale"])
    assert layer["w_f8"].dtype == jnp.float8_e4m3fn and layer["scale"].shape == ()
    assert layer["w_f8"].shape == (3, 16, 64)  # [*out, *in]: K-major, as cuBLASLt's FP8 GEMM reads its weight
    assert np.log2(scale) == round(np.log2(scale))  # a power of two: exact in bf16
    assert 224 < np.abs(np.asarray(layer["w_f8"], np.float32)).max() <= fp8.E4M3_MAX  # the range is used
    err = np.abs(np.asarray(fp8.dequantize(layer, 1)) - w)
    # normals: half a step of the 3-bit mantissa, 2^-4 relative; subnormals: half their step, 2^-10 * scale
    assert np.all(err <= 2.0**-4 * np.abs(w) + 2.0**-10 * scale)
    zeros, zero_scale = fp8.quantize(jnp.zeros((4, 4)))
    assert float(zero_scale) == 1.0 and not np.any(np.asarray(zeros, np.float32))


def test_serving_params_put_only_the_slow_blocks_dense_weights_in_fp8(model):
    cfg, params, _ = model
    compute = Compute(slow_gemm="fp8")
    served = serving_params(params, compute)
    f8 = [x for x in jax.tree.leaves(served) if x.dtype == jnp.float8_e4m3fn]
    assert len(f8) == len(fp8.BLOCK_DENSES) * (cfg.slow_layers + cfg.vit_layers)  # and nothing else
    assert "w" in params["slow"]["backbone"][0]["attn"]["qkv"]  # the checkpoint's params are left as they are
    assert served["expert"] is params["expert"] and served["cache_projection"] is params["cache_projection"]
    jax.tree.map(np.testing.assert_array_equal, serving_params(served, compute), served)  # idempotent


def test_bad_slow_gemm_and_params_in_the_wrong_form_are_named(model):
    cfg, params, obs = model
    with pytest.raises(ValueError, match=r"slow_gemm='int8': expected one of \('native', 'fp8', 'fp8_static', "
                                         r"'fp8_bounded'\)"):
        Compute(slow_gemm="int8")
    with pytest.raises(ValueError, match="slow_gemm='fp8' reads .FP8, dynamic.*: make its params with serving_params"):
        policy.slow_stream(params, obs, cfg, compute=Compute(slow_gemm="fp8"))
    served = serving_params(params, Compute(slow_gemm="fp8"))
    with pytest.raises(ValueError, match="slow_gemm='native' reads .float."):
        policy.slow_stream(served, obs, cfg)
    with pytest.raises(ValueError, match="slow_gemm='fp8_static' reads .FP8, static activation scales."):
        policy.slow_stream(served, obs, cfg, compute=Compute(slow_gemm="fp8_static"))


def test_the_three_fp8_forms_are_told_apart(model):
    cfg, params, obs = model
    blocks = cfg.slow_layers + cfg.vit_layers
    static = serving_params(params, Compute(slow_gemm="fp8_static"))
    bounded = serving_params(params, Compute(slow_gemm="fp8_bounded"))
    named = (rf"{blocks} of the slow stream's {blocks} transformer blocks are not in the form slow_gemm='fp8_bounded' "
             r"reads \(FP8, static activation scales of all four dense layers\) but "
             rf"{blocks} in that of slow_gemm='fp8_static' \(FP8, static activation scales of q/k/v and fc1\): make")
    with pytest.raises(ValueError, match=named):
        policy.slow_stream(static, obs, cfg, compute=Compute(slow_gemm="fp8_bounded"))
    with pytest.raises(ValueError, match=r"slow_gemm='fp8_static' reads .* but \d+ in that of slow_gemm='fp8_bounded'"):
        policy.slow_stream(bounded, obs, cfg, compute=Compute(slow_gemm="fp8_static"))
    with pytest.raises(ValueError, match=r"slow_gemm='fp8' reads .* but \d+ in that of slow_gemm='fp8_bounded'"):
        policy.slow_stream(bounded, obs, cfg, compute=Compute(slow_gemm="fp8"))
    # a block in a form serving_params never makes (here: only o's scale static) is named as such
    odd = serving_params(params, Compute(slow_gemm="fp8"))
    o = odd["slow"]["backbone"][0]["attn"]["o"]
    odd["slow"]["backbone"][0]["attn"]["o"] = {**o, "x_scale": jnp.float32(1)}
    with pytest.raises(ValueError, match=r"1 of the .* but 1 in no form serving_params makes: make"):
        policy.slow_stream(odd, obs, cfg, compute=Compute(slow_gemm="fp8"))


def test_serve_bench_and_the_accuracy_table_name_the_fp8_options():
    from atvla_jax.bench import serving_accuracy as acc
    from atvla_jax.bench.serve_bench import compute_of, parse_args

    args = parse_args(["--slow-gemm", "fp8", "--slow-attention", "cudnn", "--dtype", "bf16"])
    assert compute_of(args) == Compute(dtype="bfloat16", slow_attention="cudnn", slow_gemm="fp8")
    cpu = acc.selected(None, "cpu")
    assert cpu["bf16 slow fp8"] == {"dtype": "bfloat16", "slow_gemm": "fp8"}  # FP8 itself runs anywhere
    assert "bf16 slow cudnn + fp8" not in cpu and "bf16 slow cudnn + fp8" in acc.selected(None, "gpu")
    assert cpu["bf16 slow fp8 static"] == {"dtype": "bfloat16", "slow_gemm": "fp8_static"}
    assert cpu["bf16 slow fp8 bounded"] == {"dtype": "bfloat16", "slow_gemm": "fp8_bounded"}
    assert "bf16 slow cudnn + fp8 bounded" not in cpu and "bf16 slow cudnn + fp8 bounded" in acc.selected(None, "gpu")
    assert compute_of(parse_args(["--slow-gemm", "fp8_bounded"])).slow_gemm == "fp8_bounded"
