"""Tactile gate: an MLP on the tactile token -> contact logit; active when sigmoid(logit) > threshold.

Trained with binary cross-entropy L_g against the per-frame contact label (paper Sec. 3.2).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from atvla_jax.config import Config
from atvla_jax.layers import init_mlp, mlp


def init_tactile_gate(key, cfg: Config) -> dict:
    return init_mlp(key, cfg.expert_width, cfg.gate_hidden, 1)


def tactile_gate(params: dict, tactile_token: jax.Array) -> jax.Array:
    """Tactile token `[B, D]` -> contact logit `[B]` (f32, so the threshold test is dtype-independent)."""
    return mlp(params, tactile_token.astype(jnp.float32))[:, 0]


def gate_active(logit: jax.Array, cfg: Config) -> jax.Array:
    """`[B]` bool: the gate is active (contact) when sigmoid(logit) > threshold."""
    return jax.nn.sigmoid(logit) > cfg.gate_threshold


def gate_loss(logit: jax.Array, contact: jax.Array) -> jax.Array:
    """Mean binary cross-entropy L_g of logits `[B]` against 0/1 labels `[B]`."""
    contact = contact.astype(jnp.float32)
    return jnp.mean(jax.nn.softplus(logit) - contact * logit)
