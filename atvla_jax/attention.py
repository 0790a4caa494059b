"""Grouped-query attention: the one attention kernel used by the slow stream and the action expert.

Letters in einsum strings: b batch, s query tokens, t key tokens, k KV heads, g query heads per KV head,
d head dim, m model width.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from atvla_jax.layers import init_dense

NEG_INF = -1e30


def init_attention(key, d_model: int, heads: int, kv_heads: int, head_dim: int, *, with_kv: bool = True) -> dict:
    """Q (and K, V unless `with_kv=False`, as in cross-attention to a precomputed cache) and O projections."""
    kq, kk, kv, ko = jax.random.split(key, 4)
    params = {
        "q": init_dense(kq, d_model, (heads, head_dim), bias=False),
        "o": {"w": jax.random.normal(ko, (heads, head_dim, d_model), jnp.float32) / (heads * head_dim) ** 0.5},
    }
    if with_kv:
        params["k"] = init_dense(kk, d_model, (kv_heads, head_dim), bias=False)
        params["v"] = init_dense(kv, d_model, (kv_heads, head_dim), bias=False)
    return params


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
    """`[B, S, M] -> [B, S, Hq, Dh]`."""
    return jnp.einsum("bsm,mhd->bshd", x, params["q"]["w"].astype(x.dtype))


def project_kv(params: dict, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """`[B, T, M] -> ([B, T, Hkv, Dh], [B, T, Hkv, Dh])`."""
    k = jnp.einsum("btm,mkd->btkd", x, params["k"]["w"].astype(x.dtype))
    v = jnp.einsum("btm,mkd->btkd", x, params["v"]["w"].astype(x.dtype))
    return k, v


def project_out(params: dict, o: jax.Array) -> jax.Array:
    """`[B, S, Hq, Dh] -> [B, S, M]`."""
    return jnp.einsum("bshd,hdm->bsm", o, params["o"]["w"].astype(o.dtype))


def self_attention(params: dict, x: jax.Array, mask: jax.Array | None = None, *, return_weights: bool = False):
    """Bidirectional self-attention over `x [B, S, M]` (mask `[B, S]` marks valid keys)."""
    k, v = project_kv(params, x)
    out, weights = attend(project_q(params, x), k, v, mask)
    y = project_out(params, out)
    return (y, weights) if return_weights else y
