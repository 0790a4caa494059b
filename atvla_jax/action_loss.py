"""The action loss L_a (paper Sec. 3.4): flow matching of the action expert on a batch's target chunks.

One body for AT-VLA (`policy.loss`) and for the baselines that share its expert (`atvla_jax.baselines`).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from atvla_jax.action_expert import action_expert, layer_caches, time_conditioning
from atvla_jax.config import COMPUTE, Compute, Config
from atvla_jax.flow_matching import flow_matching_loss, interpolate, sample_time
from atvla_jax.slow_cache import SlowCache


def action_loss(expert: dict, cond: jax.Array, cache: SlowCache, actions: jax.Array, action_mask: jax.Array, key,
                cfg: Config, *, compute: Compute = COMPUTE) -> jax.Array:
    """Masked flow-matching loss of the expert `expert` given condition tokens `cond [B, D]`, the SlowCache, the
    normalized target chunks `actions [B, H, A]` and `action_mask [B, H]` (0 past the episode end); a scalar."""
    k_time, k_noise = jax.random.split(key)
    actions = actions.astype(jnp.float32)
    mask = action_mask.astype(jnp.float32)
    # a masked slot never enters the loss, but its value does enter x_t: keep a NaN there out of the arithmetic
    actions = jnp.where(jnp.isfinite(actions) | (mask[..., None] > 0), actions, 0.0)
    t = sample_time(k_time, actions.shape[0], cfg)
    noise = jax.random.normal(k_noise, actions.shape, jnp.float32)
    x_t, u = interpolate(actions, noise, t)
    block_mod, final_mod = time_conditioning(expert, t, cfg)  # [B, 9, D], [B, 2, D]
    v = action_expert(expert, cond, x_t, block_mod, final_mod, layer_caches(cache, compute), cache.mask, cfg,
                      compute=compute)
    return flow_matching_loss(v, u, mask)
