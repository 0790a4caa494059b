"""AdamW with linear warm-up + cosine decay and global-norm clipping, in jax.numpy.

In the style of `jax.example_libraries.optimizers`: an optimizer is a NamedTuple of pure functions
lifted over any pytree. Leaves whose `trainable` flag is False are left untouched and carry a scalar
placeholder instead of moment buffers (a frozen slow stream costs no optimizer memory).
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True, kw_only=True)
class AdamWConfig:
    lr: float = 3e-4
    warmup_steps: int = 50
    total_steps: int = 1000
    min_lr_ratio: float = 0.1   # cosine decays to lr * min_lr_ratio
    b1: float = 0.9
    b2: float = 0.95
    eps: float = 1e-8
    weight_decay: float = 1e-4  # decoupled; applied only to leaves with ndim >= 2 (not biases, norms)
    clip_norm: float = 1.0      # global-norm clipping threshold; <= 0 disables


class AdamWState(NamedTuple):
    mu: Any  # first moments, same tree as params
    nu: Any  # second moments


class Optimizer(NamedTuple):
    init: Callable[[Any], AdamWState]
    update: Callable[..., tuple[Any, AdamWState, dict]]


def warmup_cosine(step, cfg: AdamWConfig):
    """Learning rate at `step` (0-based, traced): linear warm-up to cfg.lr, then cosine to min."""
    step = jnp.asarray(step, jnp.float32)
    warm = cfg.lr * (step + 1.0) / max(cfg.warmup_steps, 1)
    decay_steps = max(cfg.total_steps - cfg.warmup_steps, 1)
    frac = jnp.clip((step - cfg.warmup_steps) / decay_steps, 0.0, 1.0)
    floor = cfg.lr * cfg.min_lr_ratio
    cosine = floor + 0.5 * (cfg.lr - floor) * (1.0 + jnp.cos(jnp.pi * frac))
    return jnp.where(step < cfg.warmup_steps, warm, cosine)


def global_norm(tree) -> jax.Array:
    """sqrt of the sum of squares of every leaf (f32)."""
    leaves = jax.tree.leaves(tree)
    return jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in leaves))


def clip_by_global_norm(grads, max_norm: float):
    """Scale `grads` so that their global norm is at most `max_norm`; returns (grads, norm before)."""
    norm = global_norm(grads)
    if max_norm <= 0:
        return grads, norm
    scale = jnp.minimum(1.0, max_norm / (norm + 1e-12))
    return jax.tree.map(lambda g: g * scale.astype(g.dtype), grads), norm


def adamw(cfg: AdamWConfig, trainable=None) -> Optimizer:
    """AdamW over a params pytree; `trainable` is a matching pytree of Python bools (None = all)."""

    def flags(params):
        return jax.tree.map(lambda _: True, params) if trainable is None else trainable

    def init(params) -> AdamWState:
        zeros = lambda p, t: jnp.zeros_like(p, jnp.float32) if t else jnp.zeros((), jnp.float32)
        mu = jax.tree.map(zeros, params, flags(params))
        return AdamWState(mu=mu, nu=jax.tree.map(zeros, params, flags(params)))

    def update(step, grads, state: AdamWState, params):
        """One AdamW step at 0-based `step`; returns (new params, new state, stats)."""
        mask = flags(params)
        grads = jax.tree.map(lambda g, t: g if t else jnp.zeros((), g.dtype), grads, mask)
        grads, gnorm = clip_by_global_norm(grads, cfg.clip_norm)
        lr = warmup_cosine(step, cfg)
        count = jnp.asarray(step, jnp.float32) + 1.0
        bc1 = 1.0 - cfg.b1 ** count
        bc2 = 1.0 - cfg.b2 ** count

        def leaf(p, g, m, v, t):
            if not t:
                return p, m, v
            g = g.astype(jnp.float32)
            m = cfg.b1 * m + (1.0 - cfg.b1) * g
            v = cfg.b2 * v + (1.0 - cfg.b2) * jnp.square(g)
            delta = (m / bc1) / (jnp.sqrt(v / bc2) + cfg.eps)
            if p.ndim >= 2:
                delta = delta + cfg.weight_decay * p.astype(jnp.float32)
            return (p.astype(jnp.float32) - lr * delta).astype(p.dtype), m, v

        treedef = jax.tree.structure(params)
        columns = [treedef.flatten_up_to(t) for t in (params, grads, state.mu, state.nu, mask)]
        new_p, new_m, new_v = zip(*(leaf(*xs) for xs in zip(*columns)))
        build = lambda xs: jax.tree.unflatten(treedef, list(xs))
        return build(new_p), AdamWState(mu=build(new_m), nu=build(new_v)), {"lr": lr, "grad_norm": gnorm}

    return Optimizer(init=init, update=update)
