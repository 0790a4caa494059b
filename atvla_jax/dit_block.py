"""DiT block of the action expert with adaLN(-Zero) on flow time.

Per block: self-attention over [condition token, H noisy action tokens], adaptive cross-attention to the
SlowCache, MLP; each sub-layer's input is LayerNorm modulated by (shift, scale) and its output scaled by a
gate, all nine vectors from the flow-time embedding (adaLN-single: a shared projection of the time
embedding plus a learned per-layer offset, zero-initialised for adaLN-Zero).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from atvla_jax.adaptive_cross_attention import cross_attention, init_cross_attention
from atvla_jax.attention import init_attention, self_attention
from atvla_jax.config import Config
from atvla_jax.layers import init_mlp, layer_norm, mlp, normal

N_MODULATIONS = 9  # (shift, scale, gate) x (self-attention, cross-attention, MLP)


def init_dit_block(key, cfg: Config) -> dict:
    ks, kc, km, kmod = jax.random.split(key, 4)
    d = cfg.expert_width
    modulation = jnp.zeros((N_MODULATIONS, d), jnp.float32)
    if not cfg.adaln_zero:
        modulation = normal(kmod, (N_MODULATIONS, d), 0.5)
    return {
        "self_attn": init_attention(ks, d, cfg.expert_heads, cfg.expert_kv_heads, cfg.expert_head_dim),
        "cross_attn": init_cross_attention(kc, cfg),
        "mlp": init_mlp(km, d, int(d * cfg.expert_mlp_ratio), d),
        "modulation": modulation,  # [9, D] per-layer offset added to the shared time modulation
    }


def _modulate(x, shift, scale):
    return layer_norm({}, x) * (1 + scale[:, None, :]) + shift[:, None, :]


def dit_block(params: dict, x: jax.Array, time_mod: jax.Array, keys: jax.Array, values: jax.Array,
              mask: jax.Array, cfg: Config, *, return_weights: bool = False, impl: str = "einsum"):
    """One block.

    x `[B, S, D]` (S = 1 + H), time_mod `[B or 1, 9, D]` (shared time modulation), this layer's cache
    laid out for `impl` (`action_expert.layer_caches`), mask `[B, T]`. Returns `[B, S, D]` (and
    cross-attention weights `[B, Hq, S, T]`, None for the fused kernels).
    """
    mod = (time_mod + params["modulation"]).astype(x.dtype)
    shift1, scale1, gate1, shift2, scale2, gate2, shift3, scale3, gate3 = (mod[:, i] for i in range(N_MODULATIONS))
    with jax.named_scope("self_attention"):
        x = x + gate1[:, None] * self_attention(params["self_attn"], _modulate(x, shift1, scale1), cfg.expert_kv_heads,
                                                  impl=impl)
    with jax.named_scope("adaptive_cross_attention"):
        y, weights = cross_attention(params["cross_attn"], _modulate(x, shift2, scale2), keys, values, mask, impl)
        x = x + gate2[:, None] * y
    with jax.named_scope("mlp"):
        x = x + gate3[:, None] * mlp(params["mlp"], _modulate(x, shift3, scale3))
    return (x, weights) if return_weights else x
