"""Flow matching (as openpi): x_t = t * noise + (1 - t) * a, target u = noise - a, t ~ Beta(1.5, 1);
Euler sampling from t = 1 (pure noise) to t = 0 in `sampler_steps(cfg, compute)` steps inside one loop (the
config's `flow_steps` unless `Compute.euler_steps` serves with fewer or more).
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from atvla_jax.config import COMPUTE, Compute, Config


def sample_time(key, batch: int, cfg: Config) -> jax.Array:
    """`[B]` flow times from Beta(a, b) squeezed into [0.001, 1] (t = 0 is the clean action)."""
    if cfg.time_beta_b == 1.0:  # Beta(a, 1) has CDF t^a: sample by inversion (the general sampler's
        # rejection loops cost seconds of CPU compile time in every train step)
        t = jax.random.uniform(key, (batch,)) ** (1.0 / cfg.time_beta_a)
    else:
        t = jax.random.beta(key, cfg.time_beta_a, cfg.time_beta_b, (batch,))
    return t * 0.999 + 0.001


def interpolate(actions: jax.Array, noise: jax.Array, t: jax.Array) -> tuple[jax.Array, jax.Array]:
    """`[B, H, A]` actions and noise, `[B]` times -> (x_t, target velocity u), both `[B, H, A]`."""
    tt = t[:, None, None]
    return tt * noise + (1.0 - tt) * actions, noise - actions


def flow_matching_loss(v: jax.Array, u: jax.Array, action_mask: jax.Array) -> jax.Array:
    """Masked mean squared velocity error: v, u `[B, H, A]`, mask `[B, H]` (0 past the episode end).

    Masked steps are selected out (`where`), not multiplied by 0, so a NaN there cannot reach the loss."""
    per_step = jnp.mean(jnp.square(v - u), axis=-1)  # [B, H]
    mask = action_mask.astype(jnp.float32)
    return jnp.sum(jnp.where(mask > 0, per_step * mask, 0.0)) / jnp.maximum(jnp.sum(mask), 1.0)


def sampler_steps(cfg: Config, compute: Compute = COMPUTE) -> int:
    """N, the Euler steps the sampler runs: `compute.euler_steps`, or the config's `flow_steps` when that is 0."""
    return compute.euler_steps or cfg.flow_steps


def time_grid(cfg: Config, compute: Compute = COMPUTE) -> jax.Array:
    """`[N]` the times at which the Euler sampler evaluates the velocity: 1, 1 - 1/N, ..., 1/N."""
    n = sampler_steps(cfg, compute)
    return 1.0 - jnp.arange(n, dtype=jnp.float32) / n


def euler_sample(velocity: Callable[[jax.Array, jax.Array], jax.Array], noise: jax.Array, cfg: Config, *,
                 compute: Compute = COMPUTE) -> jax.Array:
    """Integrate dx/dt = v from t = 1 to 0: `velocity(x [B, H, A], step i) -> [B, H, A]`, noise `[B, H, A]`
    (`compute.unroll_steps`: as straight-line code)."""
    n = sampler_steps(cfg, compute)
    dt = -1.0 / n

    def step(i, x):
        with jax.named_scope("euler_step"):
            return x + dt * velocity(x, i)

    if compute.unroll_steps:
        x = noise
        for i in range(n):
            x = step(i, x)
        return x
    return jax.lax.fori_loop(0, n, step, noise)
