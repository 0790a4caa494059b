"""Fast stream: state + touch -> condition token (query switch) -> Euler flow sampling of the action chunk.

Reads the SlowCache and never recomputes slow-stream work. Everything that does not depend on the noisy
actions (tokens, gate, the adaLN modulation of every Euler step) is computed once, before the loop.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from atvla_jax.action_expert import action_expert, layer_caches, layer_modulation, time_conditioning
from atvla_jax.adaptive_cross_attention import select_query_token
from atvla_jax.config import COMPUTE, Compute, Config
from atvla_jax.flow_matching import euler_sample, time_grid
from atvla_jax.input_faults import fast_faults, finish_actions, zero_nonfinite
from atvla_jax.slow_cache import SlowCache
from atvla_jax.state_encoder import state_encoder
from atvla_jax.tactile_encoder import tactile_encoder
from atvla_jax.tactile_gate import gate_active, tactile_gate


def fast_tokens(params: dict, obs_fast: dict, cfg: Config, *, compute: Compute = COMPUTE):
    """State token, tactile token (or None) and contact logit (or None), each `[B, D]` / `[B]`."""
    with jax.named_scope("state_encoder"):
        state_token = state_encoder(params["state_encoder"], obs_fast["state"], cfg, obs_fast.get("privileged"),
                                    compute=compute)
    if not cfg.uses_touch:
        return state_token, None, None
    with jax.named_scope("tactile_encoder"):  # a non-finite reading reads as zero touch (input_faults.TACTILE)
        touch = zero_nonfinite(obs_fast["tactile"][cfg.tactile_format])
        tactile_token = tactile_encoder(params["tactile_encoder"], touch, cfg, compute=compute)
    logit = None
    if cfg.uses_gate:
        with jax.named_scope("tactile_gate"):
            logit = tactile_gate(params["tactile_gate"], tactile_token)
    return state_token, tactile_token, logit


def query_switch(state_token, tactile_token, logit, cfg: Config, active=None):
    """Condition token `[B, D]` and gate probability `[B]` (1 for direct, 0 without touch).

    `active [B]` overrides the gate's decision (training with the contact label); None uses the gate.
    """
    batch = state_token.shape[0]
    if cfg.tactile_mode == "none":
        return state_token, jnp.zeros((batch,), jnp.float32)
    if cfg.tactile_mode == "direct":
        prob = jnp.ones((batch,), jnp.float32)
        active = jnp.ones((batch,), bool)
    else:
        prob = jax.nn.sigmoid(logit)
        active = gate_active(logit, cfg) if active is None else active
    return select_query_token(state_token, tactile_token, active, cfg), prob


def sample_actions(params: dict, cond: jax.Array, cache: SlowCache, noise: jax.Array, cfg: Config, *,
                   compute: Compute = COMPUTE) -> jax.Array:
    """Euler-integrate the expert's flow from `noise [B, H, A]` given the condition token `cond [B, D]`."""
    block_mod, final_mod = time_conditioning(params["expert"], time_grid(cfg, compute), cfg)  # [N, 9, D], [N, 2, D]
    block_mod = layer_modulation(params["expert"], block_mod, compute)  # fuse_expert: [N, L, 9, D]
    layers_kv = layer_caches(cache, compute)
    # A barrier, not a computation: without it, with 1 Euler step (the loop gone), XLA:GPU fuses the state encoder's
    # batch-1 GEMV into the first layer's token concatenate, one 164 us kernel of a 2.6 ms call on an H200
    # (docs/performance.md); the values are the same either way.
    cond = jax.lax.optimization_barrier(cond)

    def velocity(x, i):
        return action_expert(params["expert"], cond, x, block_mod[i][None], final_mod[i][None], layers_kv,
                             cache.mask, cfg, compute=compute)

    return euler_sample(velocity, noise, cfg, compute=compute)


def fast_stream(params: dict, cache: SlowCache, obs_fast: dict, key, cfg: Config, *, compute: Compute = COMPUTE):
    """`{"state": [B, 14], "tactile": {fmt: [B, P, ...]}}` + SlowCache -> (actions `[B, H, 14]`, gate_prob `[B]`,
    fault codes `[B]` int32 of the slow and fast inputs: `input_faults`, whose table says what a faulty sample gets)."""
    code = fast_faults(obs_fast, cfg)
    if cache.faults is not None:
        code = code | cache.faults
    state_token, tactile_token, logit = fast_tokens(params, obs_fast, cfg, compute=compute)
    cond, prob = query_switch(state_token, tactile_token, logit, cfg)
    noise = jax.random.normal(key, (state_token.shape[0], cfg.chunk, cfg.action_dim), jnp.float32)
    with jax.named_scope("flow_sampler"):
        actions = sample_actions(params, cond, cache, noise, cfg, compute=compute)
    actions, code = finish_actions(actions, code)
    return actions, prob, code
