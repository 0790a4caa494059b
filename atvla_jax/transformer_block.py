"""The pre-norm bidirectional transformer block of the slow stream (vision tower and backbone).

A stack is a list of per-layer param dicts, run unrolled: no per-layer weight slicing (a `lax.scan` over
stacked weights copies each layer's slice on every call, which at batch 1 costs as much as the math).
"""
from __future__ import annotations

import jax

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


def transformer_block(params: dict, x: jax.Array, mask: jax.Array | None, kv_heads: int,
                      attention: str = "einsum") -> jax.Array:
    """`x [B, T, M]`, `mask [B, T]` (valid keys) -> `[B, T, M]` (attention: `config.SLOW_ATTENTIONS`)."""
    x = x + self_attention(params["attn"], layer_norm(params["attn_norm"], x), kv_heads, mask, impl=attention)
    return x + mlp(params["mlp"], layer_norm(params["mlp_norm"], x))


def init_transformer_stack(key, n_layers: int, width: int, heads: int, kv_heads: int, head_dim: int,
                           mlp_ratio: float) -> list:
    keys = jax.random.split(key, n_layers) if n_layers else []
    return [init_transformer_block(k, width, heads, kv_heads, head_dim, mlp_ratio) for k in keys]


def transformer_stack(blocks: list, x: jax.Array, mask: jax.Array | None, kv_heads: int,
                      attention: str = "einsum") -> jax.Array:
    """Run the blocks in order over `x [B, T, M]`."""
    for block in blocks:
        with jax.named_scope("transformer_block"):
            x = transformer_block(block, x, mask, kv_heads, attention)
    return x
