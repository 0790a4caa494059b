"""The action expert: a DiT over [condition token, H noisy action tokens] predicting the flow velocity.

Time enters only through adaLN (`time_conditioning`), computed once for all Euler steps; the slow
tokens enter only through the per-layer SlowCache in the cross-attention; the condition token (state
or tactile, chosen by the adaptive query switch) is token 0 of the sequence.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from atvla_jax.attention import head_major
from atvla_jax.config import COMPUTE, Compute, Config
from atvla_jax.dit_block import N_MODULATIONS, dense_ops, dit_block, init_dit_block
from atvla_jax.dit_block import layer_modulation as block_modulation
from atvla_jax.layers import dense, init_dense, init_embedding, init_mlp, layer_norm, mlp, sinusoidal_embedding
from atvla_jax.serving_params import check_form
from atvla_jax.slow_cache import HeadMajorCache, SlowCache


def init_action_expert(key, cfg: Config) -> dict:
    kt, km, kf, ki, kp, kb, ko = jax.random.split(key, 7)
    d = cfg.expert_width
    zero = 0.0 if cfg.adaln_zero else 1.0
    return {
        "time_mlp": init_mlp(kt, cfg.time_embed_dim, d, d),
        "time_modulation": init_dense(km, d, (N_MODULATIONS, d), scale=zero),  # shared adaLN-single
        "final_modulation": init_dense(kf, d, (2, d), scale=zero),
        "action_in": init_dense(ki, cfg.action_dim, d),
        "position": init_embedding(kp, 1 + cfg.chunk, d),
        "blocks": [init_dit_block(k, cfg) for k in jax.random.split(kb, cfg.expert_layers)],
        "action_out": init_dense(ko, d, cfg.action_dim, scale=0.1),
    }


def time_conditioning(params: dict, t: jax.Array, cfg: Config) -> tuple[jax.Array, jax.Array]:
    """Flow times `t [N]` -> (block modulation `[N, 9, D]`, final modulation `[N, 2, D]`), f32."""
    emb = mlp(params["time_mlp"], sinusoidal_embedding(t, cfg.time_embed_dim))
    emb = jax.nn.silu(emb)
    return dense(params["time_modulation"], emb), dense(params["final_modulation"], emb)


def layer_modulation(params: dict, block_mod: jax.Array, compute: Compute = COMPUTE) -> jax.Array:
    """With `compute.fuse_expert`, every layer's adaLN vectors of every flow time at once: the shared time modulation
    `block_mod [N, 9, D]` plus the stacked per-layer offsets (`serving_params`) -> `[N, L, 9, D]` in the compute
    dtype, one op per call instead of one per layer-step. Otherwise `block_mod` as it is (each block adds its own)."""
    if not compute.fuse_expert:
        return block_mod
    dtype = jnp.dtype(compute.dtype)
    return (block_mod.astype(dtype)[..., None, :, :] + params["block_modulation"]).astype(dtype)


def expert_attention(compute: Compute, return_weights: bool = False) -> str:
    """The attention the expert runs: `compute.expert_attention`, but "einsum" when weights are read."""
    return "einsum" if return_weights else compute.expert_attention


def layer_caches(cache: SlowCache, compute: Compute = COMPUTE,
                 return_weights: bool = False) -> list[tuple[jax.Array, jax.Array]]:
    """Split the cache into per-layer (keys, values) laid out for the attention `action_expert` will run
    (`expert_attention`): "einsum" head-major (keys_t `[B, Hkv, Dh, T]`, values `[B, Hkv, T, Dh]`), the others
    token-major `[B, T, Hkv, Dh]` ("pallas": T padded, `kernels.attention.padded_length`).

    Done once per call, outside the Euler loop, so no step re-slices or re-lays-out the cache. A HeadMajorCache
    (`compute.cache_layout="head_major"`) is already in the einsum layout: sliced, not transposed.
    """
    n = cache.keys.shape[0]
    impl = expert_attention(compute, return_weights)
    if isinstance(cache, HeadMajorCache):
        if impl != "einsum":
            raise ValueError(f"a head-major SlowCache is read by the einsum attention, not {impl!r}")
        return [(cache.keys[i], cache.values[i]) for i in range(n)]
    if impl == "pallas":  # token-major, T padded to the kernel's key blocks (masked by `key_bias`)
        from atvla_jax.kernels.attention import pad_keys, padded_length
        t = padded_length(cache.keys.shape[2])
        return [(pad_keys(cache.keys[i], t), pad_keys(cache.values[i], t)) for i in range(n)]
    if impl != "einsum":
        return [(cache.keys[i], cache.values[i]) for i in range(n)]
    return [head_major(cache.keys[i], cache.values[i]) for i in range(n)]


def pad_tokens(x: jax.Array, compute: Compute) -> tuple[jax.Array, jax.Array | None]:
    """For the Pallas kernels (`compute.uses_pallas`) pad the tokens `[B, 1+H, D]` with zeros to a power of 2
    (Triton's blocks) and return the self-attention key mask `[B, S]` that hides the pads; else `(x, None)`.
    Masked keys get exactly zero weight, so the real tokens' outputs are those of the unpadded sequence."""
    if not compute.uses_pallas:
        return x, None
    from atvla_jax.kernels.dense import pow2_block
    b, s, _ = x.shape
    padded = pow2_block(s)
    mask = jnp.broadcast_to(jnp.arange(padded) < s, (b, padded))
    return jnp.pad(x, ((0, 0), (0, padded - s), (0, 0))), mask


def action_expert(params: dict, cond: jax.Array, x_t: jax.Array, block_mod: jax.Array, final_mod: jax.Array,
                  layers_kv: list, mask: jax.Array, cfg: Config, *, compute: Compute = COMPUTE,
                  return_weights: bool = False):
    """Predict the flow velocity.

    cond `[B, D]` condition token, x_t `[B, H, A]` noisy actions, block_mod `[B or 1, 9, D]` (with
    `compute.fuse_expert`: every layer's, `[B or 1, L, 9, D]` from `layer_modulation`), final_mod `[B or 1, 2, D]`,
    layers_kv per layer from `layer_caches(cache, compute, return_weights)`, mask `[B, T]`. Params in the form
    `compute` reads (`serving_params.serving_params` for the fused and int8 options).
    Returns v `[B, H, A]` f32 (and cross-attention weights `[L, B, Hq, 1+H, T]` if `return_weights`).
    """
    dtype = jnp.dtype(compute.dtype)
    x = jnp.concatenate([cond.astype(dtype)[:, None, :], dense(params["action_in"], x_t.astype(dtype))], axis=1)
    x = x + params["position"].astype(dtype)  # [B, 1+H, D]
    x, self_mask = pad_tokens(x, compute)
    block_mod = block_mod.astype(dtype)
    impl = expert_attention(compute, return_weights)
    if impl == "pallas":  # masks as the kernel's additive key biases, once per step (not per layer)
        from atvla_jax.kernels.attention import key_bias, padded_length
        mask, self_mask = key_bias(mask, padded_length(mask.shape[1])), key_bias(self_mask)
    ops = dense_ops(compute)
    check_form(params, compute)
    weights = []
    for i, (block, (keys, values)) in enumerate(zip(params["blocks"], layers_kv)):
        mod = block_mod[:, i] if compute.fuse_expert else block_modulation(block, block_mod, dtype)
        with jax.named_scope("dit_block"):
            x, w = dit_block(block, x, mod, keys, values, mask, cfg, ops=ops, attention=impl, self_mask=self_mask)
        weights.append(w)
    shift, scale = final_mod[:, 0].astype(dtype), final_mod[:, 1].astype(dtype)
    x = layer_norm({}, x[:, 1: 1 + cfg.chunk]) * (1 + scale[:, None]) + shift[:, None]
    v = dense(params["action_out"], x).astype(jnp.float32)
    return (v, jnp.stack(weights)) if return_weights else v
