"""State encoder: the proprioceptive state `[B, 14]` -> the state token z_S (the vanilla VLA's query)."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from atvla_jax.config import COMPUTE, PROPRIO, Compute, Config
from atvla_jax.layers import init_mlp, mlp


def init_state_encoder(key, cfg: Config) -> dict:
    return init_mlp(key, cfg.state_dim + cfg.privileged_dim, cfg.expert_width, cfg.expert_width)


def state_encoder(params: dict, state: jax.Array, cfg: Config, privileged: jax.Array | None = None, *,
                  compute: Compute = COMPUTE) -> jax.Array:
    """Normalized state `[B, state_dim]` (only the dims of `cfg.proprio`; and, when `cfg.privileged_dim`, the privileged object pose
    `[B, privileged_dim]` concatenated to it) -> state token `[B, D_expert]`."""
    dims = PROPRIO[cfg.proprio]
    if dims is not None:  # the other dims read as 0 (the training mean): the encoder never sees them
        state = state * jnp.zeros(cfg.state_dim, state.dtype).at[jnp.asarray(dims, jnp.int32)].set(1.0)
    if cfg.privileged_dim:
        state = jnp.concatenate([state, privileged.astype(state.dtype)], axis=-1)
    return mlp(params, state.astype(jnp.dtype(compute.dtype)))
