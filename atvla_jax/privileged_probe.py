"""Privileged probe: an auxiliary head that reads the object pose off the slow stream's tokens (training only).

A slow stream trained from scratch on a few hundred demos barely changes when its images do: the objects
cover a few pixels of 32 x 32 cameras, and behaviour cloning can fit most frames from the gripper's own
motion. This head makes the slow tokens carry the target object's pose: one learned query attends over
the slow tokens `[B, T, D]`, an MLP maps the pooled token to the simulator's privileged vector (the target
pose and goal, `envs_mjx` `obs["privileged"]`, normalized), and the squared error, weighted by
`cfg.aux_privileged`, joins the loss. The simulator's state is used as a training signal only (as in
asymmetric actor-critic and privileged-teacher methods); the policy still acts from pixels, language and
proprioception, and the head is never called at inference.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from atvla_jax.config import Config
from atvla_jax.layers import init_embedding, init_layer_norm, init_mlp, layer_norm, mlp


def init_privileged_probe(key, cfg: Config, dim: int) -> dict:
    kq, km = jax.random.split(key)
    return {"query": init_embedding(kq, 1, cfg.slow_width, scale=1.0), "norm": init_layer_norm(cfg.slow_width),
            "mlp": init_mlp(km, cfg.slow_width, cfg.slow_width, dim)}


def privileged_probe(params: dict, tokens: jax.Array, mask: jax.Array) -> jax.Array:
    """Slow tokens `[B, T, D]` (mask `[B, T]`) -> predicted normalized privileged vector `[B, P]` (f32)."""
    x = layer_norm(params["norm"], tokens).astype(jnp.float32)
    logits = jnp.einsum("btd,d->bt", x, params["query"][0]) * x.shape[-1] ** -0.5
    weights = jax.nn.softmax(jnp.where(mask, logits, -1e30), axis=-1)
    return mlp(params["mlp"], jnp.einsum("bt,btd->bd", weights, x))


def probe_loss(prediction: jax.Array, target: jax.Array) -> jax.Array:
    """Mean squared error over the batch and the privileged dims."""
    return jnp.mean(jnp.square(prediction - target.astype(jnp.float32)))
