"""Grouped-query attention: the one attention kernel used by the slow stream and the action expert.

Letters in einsum strings: b batch, s query tokens, t key tokens, k KV heads, g query heads per KV head,
h query heads, d head dim, m model width, j fused q/k/v heads.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from atvla_jax.layers import init_dense

NEG_INF = -1e30


def init_attention(key, d_model: int, heads: int, kv_heads: int, head_dim: int, *, with_kv: bool = True) -> dict:
    """Self-attention projections (`qkv`: one fused `[M, Hq + 2 Hkv, Dh]` weight, so one matmul) or, with
    `with_kv=False`, cross-attention to a precomputed cache (`q` only); plus the output projection `o`."""
    kq, ko = jax.random.split(key)
    n = heads + 2 * kv_heads if with_kv else heads
    return {
        ("qkv" if with_kv else "q"): init_dense(kq, d_model, (n, head_dim), bias=False),
        "o": {"w": jax.random.normal(ko, (heads, head_dim, d_model), jnp.float32) / (heads * head_dim) ** 0.5},
    }


def attend(q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array | None = None):
    """Softmax attention with grouped KV heads.

    q `[B, S, Hq, Dh]`, k and v `[B, T, Hkv, Dh]`, mask `[B, T]` (True = attend) or None.
    Returns the output `[B, S, Hq, Dh]` and the weights `[B, Hq, S, T]` (f32).
    """
    b, s, hq, dh = q.shape
    hkv = k.shape[2]
    qg = q.reshape(b, s, hkv, hq // hkv, dh)
    logits = jnp.einsum("bskgd,btkd->bkgst", qg, k, preferred_element_type=jnp.float32) * dh**-0.5
    if mask is not None:
        logits = jnp.where(mask[:, None, None, None, :], logits, NEG_INF)
    weights = jax.nn.softmax(logits, axis=-1)
    out = jnp.einsum("bkgst,btkd->bskgd", weights.astype(v.dtype), v)
    return out.reshape(b, s, hq, dh), weights.reshape(b, hq, s, -1)


def project_q(params: dict, x: jax.Array) -> jax.Array:
    """Cross-attention query `[B, S, M] -> [B, S, Hq, Dh]`."""
    return jnp.einsum("bsm,mhd->bshd", x, params["q"]["w"].astype(x.dtype))


def project_qkv(params: dict, x: jax.Array, kv_heads: int):
    """`[B, S, M]` -> q `[B, S, Hq, Dh]`, k and v `[B, S, Hkv, Dh]` from the fused weight."""
    qkv = jnp.einsum("bsm,mjd->bsjd", x, params["qkv"]["w"].astype(x.dtype))
    hq = qkv.shape[2] - 2 * kv_heads
    return qkv[:, :, :hq], qkv[:, :, hq: hq + kv_heads], qkv[:, :, hq + kv_heads:]


def project_out(params: dict, o: jax.Array) -> jax.Array:
    """`[B, S, Hq, Dh] -> [B, S, M]`."""
    return jnp.einsum("bshd,hdm->bsm", o, params["o"]["w"].astype(o.dtype))


def self_attention(params: dict, x: jax.Array, kv_heads: int, mask: jax.Array | None = None):
    """Bidirectional self-attention over `x [B, S, M]` (mask `[B, S]` marks valid keys) -> `[B, S, M]`."""
    q, k, v = project_qkv(params, x, kv_heads)
    out, _ = attend(q, k, v, mask)
    return project_out(params, out)
