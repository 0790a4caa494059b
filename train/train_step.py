"""The jitted train step: augment, loss + grads (frozen leaves under stop_gradient), AdamW, weight EMA,
donated state.

Data parallel falls out of the shardings: the batch arrives split along axis 0 over a 1-D mesh and the
state replicated, so XLA inserts the gradient all-reduce; the same code runs on 1 or N devices.
"""
from __future__ import annotations

from typing import Callable

import jax

from train import ema as ema_lib
from train.augment import Augment
from train.dataset import to_model_batch
from train.optimizer import Optimizer
from train.train_state import TrainState

LossFn = Callable[..., tuple[jax.Array, dict]]  # (params, batch, key) -> (loss, metrics)


def make_train_step(loss_fn: LossFn, optimizer: Optimizer, mesh, trainable=None, *,
                    augment: Augment | None = None, ema_decay: float = 0.0):
    """jit(state, batch) -> (state, metrics); `trainable` is a pytree of bools like params (None = all).

    `augment(key, model_batch)` (train/augment.py) runs on the float batch before the loss; `ema_decay` > 0
    updates `state.ema` (which must exist: `TrainState.create(..., ema=True)`) after every optimizer step.
    With both off the step draws the same keys as before they existed.
    """

    def step_fn(state: TrainState, batch: dict):
        key, step_key = jax.random.split(state.key)
        batch = to_model_batch(batch)
        if augment is not None:
            step_key, aug_key = jax.random.split(step_key)
            batch = augment(aug_key, batch)

        def objective(params):
            if trainable is not None:  # symbolic-zero tangents: no backward pass through frozen parts
                params = jax.tree.map(lambda p, t: p if t else jax.lax.stop_gradient(p), params, trainable)
            return loss_fn(params, batch, step_key)

        (loss, metrics), grads = jax.value_and_grad(objective, has_aux=True)(state.params)
        params, opt_state, stats = optimizer.update(state.step, grads, state.opt_state, state.params)
        ema = state.ema
        if ema_decay > 0:
            if ema is None:
                raise ValueError("ema_decay > 0 needs a TrainState with an EMA (TrainState.create(..., ema=True))")
            ema = ema_lib.update(ema, params, state.step, ema_decay, trainable)
        metrics = {"loss": loss, **metrics, **stats}
        new_state = TrainState(params=params, opt_state=opt_state, step=state.step + 1, key=key, ema=ema)
        return new_state, metrics

    # No explicit out_shardings: the replicated inputs propagate to the outputs, and pinning them made
    # XLA:CPU steps 10-30x slower in jax 0.10 (measured: 0.9 s -> 30 s per sim_small step).
    del mesh  # the mesh is carried by the shardings of the inputs
    return jax.jit(step_fn, donate_argnums=0)
