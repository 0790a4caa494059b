"""Adaptive cross-attention (paper Sec. 3.2): the query switch, and attention to the SlowCache.

The slow tokens (image + text) are keys and values; the action expert's condition token is the query
token. With the gate inactive it is the state token z_S, exactly as in the vanilla VLA; with the gate
active it is the tactile token z_T. The switch is a per-sample select (`jnp.where`) on the token, so an
inactive gate leaves every later operation identical to the vanilla computation.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from atvla_jax.attention import attend, attend_tokens, init_attention
from atvla_jax.config import Config


def select_query_token(state_token: jax.Array, tactile_token: jax.Array | None, active: jax.Array | None,
                       cfg: Config) -> jax.Array:
    """The condition/query token `[B, D]`: z_T where `active [B]` (+ z_S if `keep_state_in_contact`), else z_S."""
    if tactile_token is None:  # Ex0: no touch at all
        return state_token
    contact_token = tactile_token + state_token if cfg.keep_state_in_contact else tactile_token
    return jnp.where(active[:, None], contact_token.astype(state_token.dtype), state_token)


def init_cross_attention(key, cfg: Config) -> dict:
    """Q and O only: keys and values come precomputed from the SlowCache."""
    return init_attention(key, cfg.expert_width, cfg.expert_heads, cfg.expert_kv_heads, cfg.expert_head_dim,
                          with_kv=False)


def attend_cache(q: jax.Array, keys: jax.Array, values: jax.Array, mask: jax.Array, impl: str):
    """Queries `q [B, S, Hq, Dh]` against one layer's cache, laid out by `action_expert.layer_caches` for the
    attention `impl` runs: "einsum" head-major keys_t `[B, Hkv, Dh, T]` and values `[B, Hkv, T, Dh]`, the others
    token-major `[B, T, Hkv, Dh]` both ("pallas": T padded, and `mask` is the key bias `kernels.attention.key_bias`)
    -> (`[B, S, Hq * Dh]`, weights `[B, Hq, S, T]`; None but for "einsum")."""
    if impl == "einsum":  # the cache is already head-major, and only this path returns weights
        return attend(q, keys.astype(q.dtype), values.astype(q.dtype), mask)
    return attend_tokens(q, keys, values, mask, impl), None
