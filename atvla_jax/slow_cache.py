"""The SlowCache: per action-expert layer, the keys and values of the slow-stream tokens.

The slow stream runs rarely (every 3rd control step while the gate is active); the fast stream reads
this cache in every cross-attention of every denoising step and never recomputes it.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from atvla_jax.config import Config
from atvla_jax.layers import init_layer_norm, layer_norm, normal


class SlowCache(NamedTuple):
    keys: jax.Array  # [L, B, T, Hkv, Dh] one slab per action-expert layer
    values: jax.Array  # [L, B, T, Hkv, Dh]
    mask: jax.Array  # [B, T] bool, True = a real token (padding text tokens are False)
    faults: jax.Array | None = None  # [B] int32 fault codes of the slow inputs (atvla_jax.input_faults; 0 = valid)


def init_cache_projection(key, cfg: Config) -> dict:
    """Per expert layer K and V projections from the slow width: `[L, D_slow, Hkv, Dh]` each."""
    kk, kv = jax.random.split(key)
    shape = (cfg.expert_layers, cfg.slow_width, cfg.expert_kv_heads, cfg.expert_head_dim)
    scale = cfg.slow_width**-0.5
    return {
        "norm": init_layer_norm(cfg.slow_width),
        "k": normal(kk, shape, scale),
        "v": normal(kv, shape, scale),
    }


def cache_projection(params: dict, tokens: jax.Array, mask: jax.Array) -> SlowCache:
    """Slow-stream output `[B, T, D_slow]` and its mask `[B, T]` -> SlowCache."""
    x = layer_norm(params["norm"], tokens)
    keys = jnp.einsum("btm,lmkd->lbtkd", x, params["k"].astype(x.dtype))
    values = jnp.einsum("btm,lmkd->lbtkd", x, params["v"].astype(x.dtype))
    return SlowCache(keys=keys, values=values, mask=mask)
