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


class HeadMajorCache(NamedTuple):
    """The SlowCache in the layout the einsum attention reads (`Compute(cache_layout="head_major")`): the slow
    stream lays it out once, so the fast-stream calls that reuse it do not each transpose it."""
    keys: jax.Array  # [L, B, Hkv, Dh, T]
    values: jax.Array  # [L, B, Hkv, T, Dh]
    mask: jax.Array  # [B, T] bool
    faults: jax.Array | None = None  # [B] int32


def to_layout(cache, layout: str):
    """The same cache in `layout` ("token_major" -> SlowCache, "head_major" -> HeadMajorCache): a transpose."""
    if layout == "head_major" and not isinstance(cache, HeadMajorCache):
        from atvla_jax.attention import head_major  # the einsum attention's layout, per layer
        return HeadMajorCache(*jax.vmap(head_major)(cache.keys, cache.values), cache.mask, cache.faults)
    if layout == "token_major" and isinstance(cache, HeadMajorCache):
        return SlowCache(cache.keys.transpose(0, 1, 4, 2, 3), cache.values.transpose(0, 1, 3, 2, 4), cache.mask,
                         cache.faults)
    return cache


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


def cache_projection(params: dict, tokens: jax.Array, mask: jax.Array,
                     layout: str = "token_major") -> SlowCache | HeadMajorCache:
    """Slow-stream output `[B, T, D_slow]` and its mask `[B, T]` -> SlowCache, or with `layout="head_major"` the
    same numbers as a HeadMajorCache (`config.CACHE_LAYOUTS`)."""
    x = layer_norm(params["norm"], tokens)
    k, v = params["k"].astype(x.dtype), params["v"].astype(x.dtype)
    if layout == "head_major":
        return HeadMajorCache(keys=jnp.einsum("btm,lmkd->lbkdt", x, k), values=jnp.einsum("btm,lmkd->lbktd", x, v),
                              mask=mask)
    return SlowCache(keys=jnp.einsum("btm,lmkd->lbtkd", x, k), values=jnp.einsum("btm,lmkd->lbtkd", x, v), mask=mask)
