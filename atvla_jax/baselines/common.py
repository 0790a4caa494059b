"""What both baselines share: sampling a chunk from a condition token and a SlowCache, and the training loss.

A baseline module provides `slow_stream(params, obs_slow, cfg, compute=) -> cache` (what is kept between fast calls)
and `condition(params, cache, obs_fast, cfg, compute=) -> (cond [B, D], SlowCache)` (the action expert's condition
token and the cache it attends to). The loss trains exactly what `fast_stream` runs: slow stream, condition, flow
matching. `compute` (`config.Compute`) is how the model runs (dtype, kernels), as for AT-VLA.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from atvla_jax import input_faults, observations
from atvla_jax.action_loss import action_loss
from atvla_jax.config import COMPUTE, Compute, Config
from atvla_jax.fast_stream import sample_actions


def fast_stream(condition, params: dict, cache, obs_fast: dict, key, cfg: Config, *, compute: Compute = COMPUTE):
    """-> (actions `[B, H, A]`, touch weight `[B]`: 1, as touch conditions every call); a sample with a bad state or
    privileged input gets NaN actions (`input_faults`), a bad touch reading reads as zero touch."""
    obs_fast = observations.select_fast(obs_fast, cfg)
    code = input_faults.fast_faults(obs_fast, cfg)
    cond, slow_cache = condition(params, cache, obs_fast, cfg, compute=compute)
    if slow_cache.faults is not None:
        code = code | slow_cache.faults
    noise = jax.random.normal(key, (cond.shape[0], cfg.chunk, cfg.action_dim), jnp.float32)
    with jax.named_scope("flow_sampler"):
        actions = sample_actions(params, cond, slow_cache, noise, cfg, compute=compute)
    actions, _ = input_faults.finish_actions(actions, code)
    return actions, jnp.ones((cond.shape[0],), jnp.float32)


def loss(slow_stream, condition, params: dict, batch: dict, key, cfg: Config, *, compute: Compute = COMPUTE):
    """(L_a, metrics) on a training batch (docs/interfaces.md); NaN when any sample has a bad value."""
    batch = observations.select_batch(batch, cfg)
    observations.check_batch(batch, cfg)
    code = input_faults.batch_faults(batch, cfg)
    cache = slow_stream(params, batch["slow"], cfg, compute=compute)
    cond, slow_cache = condition(params, cache, batch["fast"], cfg, compute=compute)
    l_a = action_loss(params["expert"], cond, slow_cache, batch["actions"], batch["action_mask"], key, cfg,
                      compute=compute)
    total = jnp.where(jnp.any(code != 0), jnp.nan, l_a)  # a faulty sample is never trained on silently
    return total, {"action_loss": l_a, "loss": total}
