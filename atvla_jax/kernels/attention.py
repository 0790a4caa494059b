"""A Pallas attention kernel for the action expert at serving batch: one launch per attention.

Grid (batch, query heads); program (b, h) holds its S query rows of head h and walks the keys of KV
head h // G (grouped-query attention) in `block_t` chunks with an online softmax (f32 statistics), so
neither the logits nor the weights ever leave the chip. Keys and values are token-major `[B, T, Hkv, Dh]`
-- the SlowCache's own layout, read in place -- with T a multiple of `block_t` (`pad_keys`) and masking
done by an additive key bias `[B, T]` (`key_bias`: 0 = attend, -1e30 = masked), computed once per call.
S, Dh and `block_t` must be powers of 2 >= 16 (Triton's blocks); on CPU it runs in Pallas' interpreter.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from atvla_jax.kernels.dense import TRITON, block_slice, check_block, dot, interpret_mode, pow2_block

BLOCK_T = 64
MASKED = -1e30  # a masked key's bias: finite, so a block with no attended key gives no inf - inf

def padded_length(t: int, block_t: int = BLOCK_T) -> int:
    """T rounded up to a multiple of `block_t` (itself shrunk to the next power of 2 >= 16 of a short T)."""
    block_t = min(block_t, pow2_block(t))
    return -(-t // block_t) * block_t


def pad_keys(k: jax.Array, t_padded: int) -> jax.Array:
    """Keys or values `[B, T, Hkv, Dh]` -> `[B, t_padded, Hkv, Dh]` (zeros after T; `key_bias` masks them)."""
    return jnp.pad(k, ((0, 0), (0, t_padded - k.shape[1]), (0, 0), (0, 0)))


def key_bias(mask: jax.Array, t_padded: int | None = None) -> jax.Array:
    """Key mask `[B, T]` (True = attend) -> additive f32 bias `[B, t_padded]`: 0 where attended, `MASKED`
    else (the pads too)."""
    t_padded = mask.shape[1] if t_padded is None else t_padded
    mask = jnp.pad(mask, ((0, 0), (0, t_padded - mask.shape[1])))
    return jnp.where(mask, 0.0, MASKED).astype(jnp.float32)


def _attention_kernel(q_ref, k_ref, v_ref, bias_ref, o_ref, *, block_t: int):
    s, dh = q_ref.shape
    q = q_ref[...]

    def body(i, carry):
        o, m, l = carry
        c = block_slice(i, block_t)
        logits = dot(q, k_ref[c, :], trans_b=True) * (dh ** -0.5) + bias_ref[c][None, :]  # [S, block_t]
        m_next = jnp.maximum(m, logits.max(-1))
        correction = jnp.exp(m - m_next)
        p = jnp.exp(logits - m_next[:, None])
        v = v_ref[c, :]
        return correction[:, None] * o + dot(p.astype(v.dtype), v), m_next, correction * l + p.sum(-1)

    init = (jnp.zeros((s, dh), jnp.float32), jnp.full((s,), -jnp.inf, jnp.float32), jnp.zeros((s,), jnp.float32))
    o, _, l = jax.lax.fori_loop(0, k_ref.shape[0] // block_t, body, init)
    o_ref[...] = (o / l[:, None]).astype(o_ref.dtype)


def kernel_name(s: int, t: int, hq: int, hkv: int, dh: int, block_t: int) -> str:
    """The kernel's name in profiles: S queries x T keys, heads, head dim and key block."""
    return f"pallas_attention_{s}x{t}_h{hq}_kv{hkv}_d{dh}_t{block_t}"


@functools.partial(jax.jit, static_argnames=("block_t",))
def pallas_attention(q: jax.Array, k: jax.Array, v: jax.Array, bias: jax.Array, *, block_t: int = BLOCK_T) -> jax.Array:
    """Softmax attention: q `[B, S, Hq, Dh]`, token-major k and v `[B, T, Hkv, Dh]`, bias `[B, T]` (f32,
    added to the logits; every row needs one finite entry) -> `[B, S, Hq * Dh]` in q's dtype."""
    b, s, hq, dh = q.shape
    t, hkv = k.shape[1], k.shape[2]
    if k.shape != (b, t, hkv, dh) or v.shape != k.shape or bias.shape != (b, t) or hq % hkv:
        raise ValueError(f"pallas_attention: q {q.shape}, k {k.shape}, v {v.shape}, bias {bias.shape}")
    block_t = min(block_t, t)
    check_block("query rows S", s, s, "S")
    check_block("head dim", dh, dh, "Dh")
    check_block("block_t", block_t, t, "T (pad it: pad_keys)")
    g = hq // hkv
    out = pl.pallas_call(
        functools.partial(_attention_kernel, block_t=block_t),
        out_shape=jax.ShapeDtypeStruct((b, s, hq, dh), q.dtype), grid=(b, hq),
        in_specs=[pl.BlockSpec((pl.squeezed, s, pl.squeezed, dh), lambda i, h: (i, 0, h, 0)),
                  pl.BlockSpec((pl.squeezed, t, pl.squeezed, dh), lambda i, h: (i, 0, h // g, 0)),
                  pl.BlockSpec((pl.squeezed, t, pl.squeezed, dh), lambda i, h: (i, 0, h // g, 0)),
                  pl.BlockSpec((pl.squeezed, t), lambda i, h: (i, 0))],
        out_specs=pl.BlockSpec((pl.squeezed, s, pl.squeezed, dh), lambda i, h: (i, 0, h, 0)),
        interpret=interpret_mode(), compiler_params=TRITON,
        name=kernel_name(s, t, hq, hkv, dh, block_t))(q, k.astype(q.dtype), v.astype(q.dtype), bias)
    return out.reshape(b, s, hq * dh)
