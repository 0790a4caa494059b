"""TrainState: everything a train step replaces (params, optimizer moments, step, rng key, weight EMA)."""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from train import ema as ema_lib
from train.optimizer import AdamWState, Optimizer


class TrainState(NamedTuple):
    params: Any
    opt_state: AdamWState
    step: jax.Array  # int32 [], number of optimizer steps taken
    key: jax.Array   # uint32 [2] raw PRNG key, split once per step
    ema: Any = None  # EMA of params (train/ema.py), same tree; None when off, so it has no checkpoint leaves

    @classmethod
    def create(cls, params, optimizer: Optimizer, key, *, ema: bool = False) -> "TrainState":
        return cls(params=params, opt_state=optimizer.init(params), step=jnp.zeros((), jnp.int32),
                   key=jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key,
                   ema=ema_lib.init(params) if ema else None)
