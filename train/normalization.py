"""Per-dimension normalization of state and action (zero mean, unit std), stats from the training data.

Works on numpy and jax arrays alike; the stats travel with checkpoints as plain JSON lists.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

STD_FLOOR = 1e-2  # dims that never move (e.g. a fixed roll) would otherwise blow up to huge values


class NormStats(NamedTuple):
    state_mean: np.ndarray  # [14]
    state_std: np.ndarray   # [14]
    action_mean: np.ndarray  # [14]
    action_std: np.ndarray   # [14]
    relative_actions: bool = False  # the action stats (and the policy's chunks) are `train.action_space` relative
    privileged_mean: np.ndarray | None = None  # [P] of obs["privileged"], for models with cfg.privileged_dim
    privileged_std: np.ndarray | None = None

    def to_json(self) -> dict:
        out = {k: np.asarray(v, np.float64).tolist() for k, v in self._asdict().items()
               if k != "relative_actions" and v is not None}
        return {**out, "relative_actions": bool(self.relative_actions)}

    @classmethod
    def from_json(cls, d: dict) -> "NormStats":
        arrays = {k: np.asarray(d[k], np.float32) for k in cls._fields if k != "relative_actions" and k in d}
        return cls(**arrays, relative_actions=bool(d.get("relative_actions", False)))


def compute_stats(state: np.ndarray, action: np.ndarray, relative_actions: bool = False,
                  privileged: np.ndarray | None = None) -> NormStats:
    """Stats over all leading axes of `state` [..., 14] and `action` [..., 14] (valid frames only), and of
    `privileged` [..., P] when given.

    With `relative_actions`, `action` holds relative chunk steps (`train.action_space.to_relative`)."""
    def moments(x):
        x = np.asarray(x, np.float64).reshape(-1, x.shape[-1])
        return x.mean(0).astype(np.float32), np.maximum(x.std(0), STD_FLOOR).astype(np.float32)
    sm, ss = moments(state)
    am, ast = moments(action)
    pm, ps = moments(privileged) if privileged is not None else (None, None)
    bad = [n for n, v in (("state", (sm, ss)), ("action", (am, ast)), ("privileged", (pm, ps)))
           if v[0] is not None and not (np.isfinite(v[0]).all() and np.isfinite(v[1]).all())]
    if bad:
        raise ValueError(f"normalization stats of {bad} are not finite: the data holds NaN or inf")
    return NormStats(state_mean=sm, state_std=ss, action_mean=am, action_std=ast, relative_actions=relative_actions,
                     privileged_mean=pm, privileged_std=ps)


def normalize(x, mean, std):
    return (x - mean) / std


def denormalize(x, mean, std):
    return x * std + mean
