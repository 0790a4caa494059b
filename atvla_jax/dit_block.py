"""DiT block of the action expert with adaLN(-Zero) on flow time.

Per block: self-attention over [condition token, H noisy action tokens], adaptive cross-attention to the
SlowCache, MLP; each sub-layer's input is LayerNorm modulated by (shift, scale) and its output scaled by a
gate, all nine vectors from the flow-time embedding (adaLN-single: a shared projection of the time
embedding plus a learned per-layer offset, zero-initialised for adaLN-Zero).

Every sub-layer is the same two dense shapes around an attention (or the GELU): `modulated` (modulate the
LayerNorm'd input, project it) and `residual` (project, add to the stream through the gate). `DenseOps` holds
the two; `dense_ops(compute)` gives them as jnp ops (`JNP_DENSE`, or `FUSED_DENSE` for `Compute.fuse_expert`) or
as the Pallas serving kernels (`kernels.dense`), so the block has one body whatever runs it. A dense weight is a
float array or, with `Compute(expert_weights="int8")`, a `quantize.Int8Weight` (`quantize.matmul` reads both).
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from atvla_jax.adaptive_cross_attention import attend_cache, init_cross_attention
from atvla_jax.attention import attend_tokens, init_attention, split_qkv
from atvla_jax.config import Compute, Config
from atvla_jax.layers import init_mlp, layer_norm, normal
from atvla_jax.quantize import dense_weight, matmul

N_MODULATIONS = 9  # (shift, scale, gate) x (self-attention, cross-attention, MLP)
CROSS_GATE = 5  # the cross-attention branch's gate among them


def init_dit_block(key, cfg: Config) -> dict:
    ks, kc, km, kmod = jax.random.split(key, 4)
    d = cfg.expert_width
    modulation = jnp.zeros((N_MODULATIONS, d), jnp.float32)
    if not cfg.adaln_zero:
        modulation = normal(kmod, (N_MODULATIONS, d), 0.5)
    if cfg.cross_gate_open:
        modulation = modulation.at[CROSS_GATE].add(1.0)
    return {
        "self_attn": init_attention(ks, d, cfg.expert_heads, cfg.expert_kv_heads, cfg.expert_head_dim),
        "cross_attn": init_cross_attention(kc, cfg),
        "mlp": init_mlp(km, d, int(d * cfg.expert_mlp_ratio), d),
        "modulation": modulation,  # [9, D] per-layer offset added to the shared time modulation
    }


def _modulate(x, shift, scale):
    return layer_norm({}, x) * (1 + scale[:, None, :]) + shift[:, None, :]


def _fused_modulate(x, shift, scale, eps: float = 1e-6):
    """`_modulate` as one f32 expression: the LayerNorm's two statistics in one pass over x (E[x], E[x^2]), the
    normalisation and the modulation before a single cast to the dtype of x (the reference casts twice)."""
    xf = x.astype(jnp.float32)
    mean = xf.mean(-1, keepdims=True)
    var = jnp.maximum(jnp.square(xf).mean(-1, keepdims=True) - jnp.square(mean), 0.0)
    y = (xf - mean) * jax.lax.rsqrt(var + eps) * (1 + scale[:, None, :].astype(jnp.float32))
    return (y + shift[:, None, :].astype(jnp.float32)).astype(x.dtype)


def _modulated(modulate):
    def modulated_dense(x, shift, scale, w, b=None, activation=None):
        """`act((LN(x) * (1 + scale) + shift) @ w + b)`: x `[B, S, K]`, shift and scale `[B or 1, K]`, w `[K, N]`
        (or a `quantize.Int8Weight`), b `[N]` or None, activation None | "gelu" -> `[B, S, N]`."""
        y = matmul(modulate(x, shift, scale), w)
        if b is not None:
            y = y + b
        return jax.nn.gelu(y, approximate=True) if activation == "gelu" else y
    return modulated_dense


modulated_dense = _modulated(_modulate)
fused_modulated_dense = _modulated(_fused_modulate)


def residual_dense(res, y, gate, w, b=None):
    """`res + gate * (y @ w + b)`: res `[B, S, N]`, y `[B, S, K]`, gate `[B or 1, N]`, w `[K, N]` (or a
    `quantize.Int8Weight`), b `[N]` or None."""
    out = matmul(y, w)
    if b is not None:
        out = out + b
    return res + gate[:, None] * out


class DenseOps(NamedTuple):
    """The block's two dense sub-layer shapes (signatures of `modulated_dense` and `residual_dense`)."""

    modulated: Callable
    residual: Callable


JNP_DENSE = DenseOps(modulated_dense, residual_dense)
FUSED_DENSE = DenseOps(fused_modulated_dense, residual_dense)


def dense_ops(compute: Compute) -> DenseOps:
    """The dense sub-layers `compute` names: jnp ops (`fuse_expert`: the fused LayerNorm + modulation), or the
    Pallas kernels (`expert_dense="pallas"`; one flow time per call)."""
    if compute.expert_dense == "pallas":
        from atvla_jax.kernels import dense  # serving kernels: imported only when selected
        return DenseOps(dense.modulated_op, dense.residual_op)
    return FUSED_DENSE if compute.fuse_expert else JNP_DENSE


def layer_modulation(params: dict, time_mod: jax.Array, dtype) -> jax.Array:
    """This block's nine adaLN vectors: the shared time modulation `time_mod [..., 9, D]` plus the block's own
    offset `[9, D]`, in `dtype`."""
    return (time_mod.astype(dtype) + params["modulation"]).astype(dtype)


def dit_block(params: dict, x: jax.Array, mod: jax.Array, keys: jax.Array, values: jax.Array,
              mask: jax.Array, cfg: Config, *, ops: DenseOps = JNP_DENSE, attention: str = "einsum",
              self_mask: jax.Array | None = None):
    """One block: returns (x `[B, S, D]`, cross-attention weights `[B, Hq, S, T]`, None unless `attention`
    is "einsum").

    x `[B, S, D]` (S = 1 + H, or padded to a power of 2 for the Pallas kernels, `action_expert.pad_tokens`,
    the pad tokens masked out as keys by `self_mask [B, S]`), mod `[B or 1, 9, D]` (this block's modulation,
    `layer_modulation`), this layer's cache laid out for `attention` (`action_expert.layer_caches`), mask `[B, T]`.
    """
    b, s, _ = x.shape
    dh = cfg.expert_head_dim
    w = lambda p, in_axes=1: dense_weight(p, x.dtype, in_axes)  # noqa: E731  [K, N] of a dense layer
    shift1, scale1, gate1, shift2, scale2, gate2, shift3, scale3, gate3 = (mod[:, i] for i in range(N_MODULATIONS))
    sa, ca, mlp = params["self_attn"], params["cross_attn"], params["mlp"]
    with jax.named_scope("self_attention"):
        qkv = ops.modulated(x, shift1, scale1, w(sa["qkv"])).reshape(b, s, -1, dh)  # [B, S, Hq + 2 Hkv, Dh]
        q, k, v = split_qkv(qkv, cfg.expert_kv_heads)
        x = ops.residual(x, attend_tokens(q, k, v, self_mask, attention), gate1, w(sa["o"], 2))
    with jax.named_scope("adaptive_cross_attention"):
        q = ops.modulated(x, shift2, scale2, w(ca["q"])).reshape(b, s, -1, dh)  # [B, S, Hq, Dh]
        out, weights = attend_cache(q, keys, values, mask, attention)
        x = ops.residual(x, out, gate2, w(ca["o"], 2))
    with jax.named_scope("mlp"):
        h = ops.modulated(x, shift3, scale3, w(mlp["fc1"]), mlp["fc1"]["b"].astype(x.dtype), "gelu")
        x = ops.residual(x, h, gate3, w(mlp["fc2"]), mlp["fc2"]["b"].astype(x.dtype))
    return x, weights
