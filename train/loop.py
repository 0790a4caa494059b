"""The host training loop: dispatch steps, log the previous step's metrics, checkpoint, progress bar.

The only host syncs are at log and checkpoint steps, and a log fetches the metrics of the step
*before* the one just dispatched, so the device always has work queued.
"""
from __future__ import annotations

import math
import time
from typing import Callable, Iterator

import jax
from tqdm import tqdm

from train.metrics import JsonlWriter


class NonFiniteLoss(FloatingPointError):
    """The training loss went NaN or inf; `step` is the first logged step that shows it."""

    def __init__(self, step: int, loss: float):
        super().__init__(f"non-finite loss {loss} at step {step}: training stopped (no checkpoint of this state)")
        self.step, self.loss = step, loss


def run_loop(state, step_fn, batches: Iterator, *, start: int, total_steps: int, writer: JsonlWriter | None,
             log_every: int = 10, ckpt_every: int = 0, save: Callable | None = None,
             samples_per_step: int = 0, desc: str = "train", progress: bool = True,
             max_seconds: float | None = None):
    """Run steps `start .. total_steps-1`; returns the final state. `save(state)` writes a checkpoint.

    `max_seconds`: stop after the step during which this much wall time has passed (the caller saves; a lent
    machine's lease). A non-finite loss raises `NonFiniteLoss` at the first logged step that shows it."""
    pending = None  # (step, metrics on device) of the step dispatched just before the current one
    t0 = time.perf_counter()

    def log(step, metrics, bar):
        row = {k: float(v) for k, v in jax.device_get(metrics).items()}
        if not math.isfinite(row["loss"]):
            raise NonFiniteLoss(step, row["loss"])
        elapsed = time.perf_counter() - t0
        row["wall_s"] = elapsed
        if samples_per_step:
            row["samples_per_s"] = samples_per_step * (step + 1 - start) / max(elapsed, 1e-9)
        if writer is not None:
            writer.write(step, row)
        if bar is not None:
            bar.set_postfix(loss=f"{row['loss']:.4f}", refresh=False)

    bar = tqdm(total=total_steps, initial=start, desc=desc, disable=not progress, dynamic_ncols=True)
    for step in range(start, total_steps):
        state, metrics = step_fn(state, next(batches))
        if pending is not None and (pending[0] % log_every == 0):
            log(*pending, bar)
        pending = (step, metrics)
        if save is not None and ckpt_every and (step + 1) % ckpt_every == 0 and step + 1 < total_steps:
            save(state)
        bar.update(1)
        if max_seconds is not None and time.perf_counter() - t0 > max_seconds:
            print(f"[{desc}] stopping at step {step + 1} of {total_steps}: time budget of {max_seconds:.0f} s spent",
                  flush=True)
            if hasattr(batches, "close"):
                batches.close()  # stop the prefetch thread now, not at interpreter exit
            break
    if pending is not None:
        log(*pending, bar)
    bar.close()
    return state
