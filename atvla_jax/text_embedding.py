"""Text embedding: instruction token ids -> tokens of the slow-stream width, plus their key mask."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from atvla_jax.config import COMPUTE, Compute, Config
from atvla_jax.layers import init_embedding


def init_text_embedding(key, cfg: Config) -> dict:
    kt, kp = jax.random.split(key)
    return {
        "token": init_embedding(kt, cfg.vocab_size, cfg.slow_width),
        "position": init_embedding(kp, cfg.max_text_tokens, cfg.slow_width),
    }


def text_embedding(params: dict, instruction: jax.Array, cfg: Config, *,
                   compute: Compute = COMPUTE) -> tuple[jax.Array, jax.Array]:
    """Token ids `[B, L]` (0 = pad, L <= max_text_tokens) -> (tokens `[B, L, D]`, valid mask `[B, L]`)."""
    dtype = jnp.dtype(compute.dtype)
    length = instruction.shape[1]
    tokens = jnp.take(params["token"], instruction, axis=0).astype(dtype)
    tokens = tokens + params["position"][:length].astype(dtype)
    return tokens, instruction != 0
