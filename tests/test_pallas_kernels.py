"""The Pallas kernels (Pallas' interpreter on CPU) against their jnp definitions, and their shape rules."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atvla_jax.attention import attend, head_major
from atvla_jax.kernels.attention import key_bias, pad_keys, padded_length, pallas_attention
from atvla_jax.kernels.dense import modulated_dense, residual_dense
from atvla_jax.layers import layer_norm

RNG = np.random.default_rng(0)


def _normal(*shape, scale=1.0):
    return jnp.asarray(RNG.standard_normal(shape) * scale, jnp.float32)


@pytest.mark.parametrize("activation", [None, "gelu"])
def test_modulated_dense_is_layer_norm_modulate_matmul(activation):
    x = _normal(2, 16, 256, scale=3.0) + 1.0
    shift, scale, w, b = _normal(256), _normal(256), _normal(256, 64, scale=1 / 16), _normal(64)
    y = modulated_dense(x, shift, scale, w, b, activation, block_n=16, block_k=64)
    ref = (layer_norm({}, x) * (1 + scale) + shift) @ w + b
    ref = jax.nn.gelu(ref, approximate=True) if activation else ref
    np.testing.assert_allclose(y, ref, atol=2e-5, rtol=1e-5)


def test_residual_dense_is_gated_residual():
    res, y, gate, w = _normal(3, 32, 64), _normal(3, 32, 128), _normal(64), _normal(128, 64, scale=0.1)
    np.testing.assert_allclose(residual_dense(res, y, gate, w), res + gate * (y @ w), atol=2e-5, rtol=1e-5)


def test_pallas_attention_matches_attend_with_grouped_heads_and_a_ragged_mask():
    q, k, v = _normal(2, 32, 4, 64), _normal(2, 100, 2, 64), _normal(2, 100, 2, 64)
    mask = jnp.asarray(RNG.random((2, 100)) < 0.6).at[:, 0].set(True)
    t = padded_length(100)
    assert t % 64 == 0 and t >= 100
    out = pallas_attention(q, pad_keys(k, t), pad_keys(v, t), key_bias(mask, t))
    np.testing.assert_allclose(out, attend(q, *head_major(k, v), mask)[0], atol=2e-6)
    assert padded_length(17) == 32 and padded_length(32) == 32
    late = mask.at[:, :70].set(False)  # the whole first key block masked: no inf - inf, no NaN
    out = pallas_attention(q, pad_keys(k, t), pad_keys(v, t), key_bias(late, t))
    np.testing.assert_allclose(out, attend(q, *head_major(k, v), late)[0], atol=2e-6)


def test_shape_rules_give_clear_errors():
    x, v = _normal(1, 17, 64), _normal(64)
    with pytest.raises(ValueError, match="power of 2"):
        modulated_dense(x, v, v, _normal(64, 64))  # 17 rows
    with pytest.raises(ValueError, match="block_k=48"):
        modulated_dense(_normal(1, 16, 96), _normal(96), _normal(96), _normal(96, 64), block_k=48)
    with pytest.raises(ValueError, match="modulated_dense"):
        modulated_dense(_normal(1, 16, 64), v, v, _normal(32, 64))
    with pytest.raises(ValueError, match="activation"):
        modulated_dense(_normal(1, 16, 64), v, v, _normal(64, 64), activation="relu")
    with pytest.raises(ValueError, match="residual_dense"):
        residual_dense(_normal(1, 16, 32), _normal(1, 16, 64), _normal(32), _normal(64, 64))
    q, k = _normal(1, 16, 2, 64), _normal(1, 100, 1, 64)
    with pytest.raises(ValueError, match="pad_keys"):
        pallas_attention(q, k, k, jnp.zeros((1, 100)))


def test_kernels_lower_to_triton_for_cuda_without_a_gpu(monkeypatch):
    """Cross-platform lowering (jax.export for "cuda") runs Pallas' Triton lowering here, on CPU: every
    kernel must become a Triton custom call (not Mosaic GPU, whose copies cap blocks at 256 per dim)."""
    from jax import export

    from atvla_jax.kernels import attention as fa
    from atvla_jax.kernels import dense as fd
    monkeypatch.setattr(fd, "interpret_mode", lambda: False)
    monkeypatch.setattr(fa, "interpret_mode", lambda: False)
    s, bf = jax.ShapeDtypeStruct, jnp.bfloat16
    kernels = {  # the kernel's profile name (kind, S x K x N, blocks) -> (function, argument shapes)
        "modulated_dense_gelu_32x1024x4096_n32_k128": (lambda x, a, c, w, b: fd.modulated_dense(x, a, c, w, b, "gelu"),
                            s((1, 32, 1024), bf), s((1024,), bf), s((1024,), bf), s((1024, 4096), bf), s((4096,), bf)),
        "residual_dense_32x4096x1024_n16_k128": (fd.residual_dense, s((1, 32, 1024), bf), s((1, 32, 4096), bf), s((1024,), bf),
                           s((4096, 1024), bf), s((1024,), bf)),
        "pallas_attention_32x832_h16_kv8_d64_t64": (fa.pallas_attention, s((1, 32, 16, 64), bf), s((1, 832, 8, 64), bf),
                            s((1, 832, 8, 64), bf), s((1, 832), jnp.float32)),
    }
    triton = "__gpu$xla.gpu.triton"
    for name, (fn, *args) in kernels.items():
        exported = export.export(jax.jit(fn), platforms=["cuda"],
                                 disabled_checks=[export.DisabledSafetyCheck.custom_call(triton)])(*args)
        text = exported.mlir_module()
        assert f"@{triton}" in text and name in text, name


def test_the_all_pallas_fast_stream_lowers_for_cuda(monkeypatch):
    """The whole `sim` fast stream with Pallas dense and attention kernels lowers for cuda on CPU."""
    import dataclasses

    from jax import export

    from atvla_jax import config, observations, policy
    from atvla_jax.bench.timing import random_obs
    from atvla_jax.kernels import attention as fa
    from atvla_jax.kernels import dense as fd
    from atvla_jax.slow_cache import SlowCache
    monkeypatch.setattr(fd, "interpret_mode", lambda: False)
    monkeypatch.setattr(fa, "interpret_mode", lambda: False)
    cfg = config.get("sim")
    compute = config.Compute(dtype="bfloat16", unroll_steps=True, expert_dense="pallas", expert_attention="pallas")
    params = jax.eval_shape(lambda k: policy.cast_params(policy.init(k, dataclasses.replace(cfg, slow_layers=1)),
                                                         jnp.bfloat16), jax.random.key(0))
    shape = (cfg.expert_layers, 1, cfg.n_slow_tokens, cfg.expert_kv_heads, cfg.expert_head_dim)
    cache = SlowCache(keys=jax.ShapeDtypeStruct(shape, jnp.bfloat16), values=jax.ShapeDtypeStruct(shape, jnp.bfloat16),
                      mask=jax.ShapeDtypeStruct((1, cfg.n_slow_tokens), jnp.bool_))
    fast_in = observations.select_fast(random_obs(cfg, 1, 0), cfg)
    triton = "__gpu$xla.gpu.triton"
    exported = export.export(jax.jit(lambda p, c, o, k: policy.fast_stream(p, c, o, k, cfg, compute=compute)),
                             platforms=["cuda"],
                             disabled_checks=[export.DisabledSafetyCheck.custom_call(triton)])(
        params, cache, fast_in, jax.random.key(1))
    text = exported.mlir_module()
    # one per distinct kernel: modulated q/k/v, q, fc1; residual o (self = cross), fc2; self and cross attention
    assert text.count(f"@{triton}") == 7
