"""Temporal ensembling of action chunks (ACT, Zhao et al. 2023): re-plan every control step and execute the
weighted mean of every chunk's prediction for the current step.

ACT weights the predictions for one step by w_i = exp(-k * i), i = 0 for the oldest, so older predictions count
more. Normalized, that is a weight proportional to exp(k * age), which a running accumulator over the chunk's
future offsets carries exactly: each step every stored prediction ages by one (its weight times exp(k)), the new
chunk enters with weight 1, offset 0 is executed, and the window shifts by one.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp


class Ensemble(NamedTuple):
    """Weighted sums over the predictions for each future offset j = 0..H-1 (j = 0: this control step)."""
    total: jnp.ndarray   # [H, A] sum of weight * predicted action
    weight: jnp.ndarray  # [H] sum of weights


def init(chunk: int, action_dim: int) -> Ensemble:
    return Ensemble(jnp.zeros((chunk, action_dim), jnp.float32), jnp.zeros((chunk,), jnp.float32))


def step(ens: Ensemble, new_chunk: jnp.ndarray, k: float) -> tuple[jnp.ndarray, Ensemble]:
    """Add the chunk `new_chunk` `[H, A]` predicted now; -> (the action to execute now `[A]`, the ensemble for the
    next control step)."""
    decay = jnp.exp(jnp.float32(k))
    total = ens.total * decay + new_chunk
    weight = ens.weight * decay + 1.0
    action = total[0] / weight[0]
    shift = lambda x: jnp.concatenate([x[1:], jnp.zeros_like(x[:1])])  # noqa: E731
    return action, Ensemble(shift(total), shift(weight))
