"""The pre-norm bidirectional transformer block of the slow stream (vision tower and backbone).

Layers are stacked: every leaf of `init_transformer_stack` has a leading `[n_layers]` axis, and
`transformer_stack` runs them with `lax.scan` (one compiled block however deep the stack).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from atvla_jax.attention import init_attention, self_attention
from atvla_jax.layers import init_layer_norm, init_mlp, layer_norm, mlp


def init_transformer_block(key, width: int, heads: int, kv_heads: int, head_dim: int, mlp_ratio: float) -> dict:
    ka, km = jax.random.split(key)
    return {
        "attn_norm": init_layer_norm(width),
        "attn": init_attention(ka, width, heads, kv_heads, head_dim),
        "mlp_norm": init_layer_norm(width),
        "mlp": init_mlp(km, width, int(width * mlp_ratio), width),
    }


def transformer_block(params: dict, x: jax.Array, mask: jax.Array | None) -> jax.Array:
    """`x [B, T, M]`, `mask [B, T]` (valid keys) -> `[B, T, M]`."""
    x = x + self_attention(params["attn"], layer_norm(params["attn_norm"], x), mask)
    return x + mlp(params["mlp"], layer_norm(params["mlp_norm"], x))


def init_transformer_stack(key, n_layers: int, width: int, heads: int, kv_heads: int, head_dim: int,
                           mlp_ratio: float) -> dict:
    if n_layers == 0:
        return {}
    keys = jax.random.split(key, n_layers)
    return jax.vmap(lambda k: init_transformer_block(k, width, heads, kv_heads, head_dim, mlp_ratio))(keys)


def transformer_stack(params: dict, x: jax.Array, mask: jax.Array | None) -> jax.Array:
    """Run the stacked blocks in order over `x [B, T, M]`."""
    if not params:  # zero layers
        return x

    def step(h, block):
        with jax.named_scope("transformer_block"):
            return transformer_block(block, h, mask), None

    x, _ = jax.lax.scan(step, x, params)
    return x
