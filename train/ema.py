"""Exponential moving average of the weights, as pure functions over a params pytree.

The average is what gets evaluated and fine-tuned from (`trainer.load_policy`); it smooths the last
steps of a noisy behaviour-cloning run. The decay warms up as min(decay, (1 + s) / (10 + s)) so the
average does not stay anchored at the random init during the first steps.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def decay_at(step, decay: float) -> jax.Array:
    """Decay applied after 0-based optimizer step `step` (traced): min(decay, (1 + step) / (10 + step))."""
    step = jnp.asarray(step, jnp.float32)
    return jnp.minimum(jnp.float32(decay), (1.0 + step) / (10.0 + step))


def init(params):
    """The average before any step: a copy of `params`."""
    return jax.tree.map(jnp.array, params)


def update(ema, params, step, decay: float, trainable=None):
    """ema <- d ema + (1 - d) params with d = decay_at(step, decay); `trainable` (pytree of bools, None =
    all) leaves frozen leaves as they are (they equal their params already, bit for bit)."""
    d = decay_at(step, decay)
    flags = jax.tree.map(lambda _: True, params) if trainable is None else trainable

    def leaf(e, p, t):
        if not t:
            return e
        return (d * e.astype(jnp.float32) + (1.0 - d) * p.astype(jnp.float32)).astype(e.dtype)

    return jax.tree.map(leaf, ema, params, flags)
