"""DiT block of the action expert with adaLN(-Zero) on flow time.

Per block: self-attention over [condition token, H noisy action tokens], adaptive cross-attention to the
SlowCache, MLP; each sub-layer's input is LayerNorm modulated by (shift, scale) and its output scaled by a
gate, all nine vectors from the flow-time embedding (adaLN-single: a shared projection of the time
embedding plus a learned per-layer offset, zero-initialised for adaLN-Zero).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from atvla_jax.adaptive_cross_attention import attend_cache, cross_attention, init_cross_attention
from atvla_jax.attention import attend_tokens, init_attention, self_attention, split_qkv
from atvla_jax.config import Config
from atvla_jax.fused_dense import modulated_dense, residual_dense
from atvla_jax.layers import init_mlp, layer_norm, mlp, normal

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


def dit_block(params: dict, x: jax.Array, time_mod: jax.Array, keys: jax.Array, values: jax.Array,
              mask: jax.Array, cfg: Config, *, return_weights: bool = False, impl: str = "einsum",
              self_mask: jax.Array | None = None):
    """One block.

    x `[B, S, D]` (S = 1 + H, or padded to a power of 2 for the Pallas kernels, `action_expert.pad_tokens`,
    the pad tokens masked out as keys by `self_mask [B, S]`), time_mod `[B or 1, 9, D]` (shared time modulation;
    1 for "pallas"), this layer's cache laid out for `impl` (`action_expert.layer_caches`), mask `[B, T]`.
    Returns `[B, S, D]` (and cross-attention weights `[B, Hq, S, T]`, None for the fused kernels).
    """
    if cfg.expert_kernels == "pallas":
        out = _dit_block_pallas(params, x, time_mod, keys, values, mask, self_mask, cfg, impl)
        return out if return_weights else out[0]
    mod = (time_mod + params["modulation"]).astype(x.dtype)
    shift1, scale1, gate1, shift2, scale2, gate2, shift3, scale3, gate3 = (mod[:, i] for i in range(N_MODULATIONS))
    with jax.named_scope("self_attention"):
        x = x + gate1[:, None] * self_attention(params["self_attn"], _modulate(x, shift1, scale1), cfg.expert_kv_heads,
                                                  self_mask, impl)
    with jax.named_scope("adaptive_cross_attention"):
        y, weights = cross_attention(params["cross_attn"], _modulate(x, shift2, scale2), keys, values, mask, impl)
        x = x + gate2[:, None] * y
    with jax.named_scope("mlp"):
        x = x + gate3[:, None] * mlp(params["mlp"], _modulate(x, shift3, scale3))
    return (x, weights) if return_weights else x


def _dit_block_pallas(params, x, time_mod, keys, values, mask, self_mask, cfg: Config, impl: str):
    """`dit_block` with each dense sub-layer as one `fused_dense` kernel (same math; the flow time shared
    by the batch, as in the fast stream's Euler steps). Returns (x `[B, S, D]`, cross weights or None)."""
    if time_mod.shape[0] != 1:
        raise ValueError(f"expert_kernels='pallas' needs one flow time for the batch (time_mod {time_mod.shape}); "
                         "training samples a time per sample: train with expert_kernels='xla'")
    b, s, d = x.shape
    dh = cfg.expert_head_dim
    w = lambda p: p["w"].astype(x.dtype)  # noqa: E731
    mod = (time_mod[0] + params["modulation"]).astype(x.dtype)  # [9, D]
    shift1, scale1, gate1, shift2, scale2, gate2, shift3, scale3, gate3 = (mod[i] for i in range(N_MODULATIONS))
    sa, ca, m = params["self_attn"], params["cross_attn"], params["mlp"]
    with jax.named_scope("self_attention"):
        qkv = modulated_dense(x, shift1, scale1, w(sa["qkv"]).reshape(d, -1)).reshape(b, s, -1, dh)
        q, k, v = split_qkv(qkv, cfg.expert_kv_heads)
        x = residual_dense(x, attend_tokens(q, k, v, self_mask, impl), gate1, w(sa["o"]).reshape(-1, d))
    with jax.named_scope("adaptive_cross_attention"):
        q = modulated_dense(x, shift2, scale2, w(ca["q"]).reshape(d, -1)).reshape(b, s, -1, dh)
        out, weights = attend_cache(q, keys, values, mask, impl)
        x = residual_dense(x, out, gate2, w(ca["o"]).reshape(-1, d))
    with jax.named_scope("mlp"):
        h = modulated_dense(x, shift3, scale3, w(m["fc1"]), m["fc1"]["b"].astype(x.dtype), "gelu")
        x = residual_dense(x, h, gate3, w(m["fc2"]), m["fc2"]["b"].astype(x.dtype))
    return x, weights
