"""The jitted train step: loss + grads (frozen leaves under stop_gradient), AdamW, donated state.

Data parallel falls out of the shardings: the batch arrives split along axis 0 over a 1-D mesh and the
state replicated, so XLA inserts the gradient all-reduce; the same code runs on 1 or N devices.
"""
from __future__ import annotations

from typing import Callable

import jax

from train.dataset import to_model_batch
from train.optimizer import Optimizer
from train.train_state import TrainState

LossFn = Callable[..., tuple[jax.Array, dict]]  # (params, batch, key) -> (loss, metrics)


def make_train_step(loss_fn: LossFn, optimizer: Optimizer, mesh, trainable=None):
    """jit(state, batch) -> (state, metrics); `trainable` is a pytree of bools like params (None = all)."""

    def step_fn(state: TrainState, batch: dict):
        key, step_key = jax.random.split(state.key)

        def objective(params):
            if trainable is not None:  # symbolic-zero tangents: no backward pass through frozen parts
                params = jax.tree.map(lambda p, t: p if t else jax.lax.stop_gradient(p), params, trainable)
            return loss_fn(params, to_model_batch(batch), step_key)

        (loss, metrics), grads = jax.value_and_grad(objective, has_aux=True)(state.params)
        params, opt_state, stats = optimizer.update(state.step, grads, state.opt_state, state.params)
        metrics = {"loss": loss, **metrics, **stats}
        new_state = TrainState(params=params, opt_state=opt_state, step=state.step + 1, key=key)
        return new_state, metrics

    # No explicit out_shardings: the replicated inputs propagate to the outputs, and pinning them made
    # XLA:CPU steps 10-30x slower in jax 0.10 (measured: 0.9 s -> 30 s per sim_small step).
    del mesh  # the mesh is carried by the shardings of the inputs
    return jax.jit(step_fn, donate_argnums=0)
