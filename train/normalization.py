"""Per-dimension normalization of state and action (zero mean, unit std), stats from the training data.

Actions are normalized per dimension over every chunk step (`action_mean` / `action_std` `[14]`, the default), or
per chunk step and dimension (`[H, 14]`, `per_step=True`, for relative chunks: the later steps of a chunk relative
to its first state spread several times wider than the first ones, so one std per dimension leaves the first steps,
the ones executed first, a fraction of a unit wide). The stats' shape says which; every consumer broadcasts them over
`[..., H, 14]` chunks (`action_stats` gives the first h steps' for a shorter prefix).

Works on numpy and jax arrays alike; the stats travel with checkpoints as plain JSON lists.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

STD_FLOOR = 1e-2  # dims that never move (e.g. a fixed roll) would otherwise blow up to huge values
# Per chunk step, the first steps of a relative chunk are narrower than STD_FLOOR (the six-task demos: 4-8 mm at
# step 0, 18-57 mm at step 15, 14-38 mm over all steps), so those stats get a floor of 1 mm / 1 mrad instead.
STEP_STD_FLOOR = 1e-3


class NormStats(NamedTuple):
    state_mean: np.ndarray  # [14]
    state_std: np.ndarray   # [14]
    action_mean: np.ndarray  # [14], or [H, 14] per chunk step
    action_std: np.ndarray   # [14], or [H, 14] per chunk step
    relative_actions: bool = False  # the action stats (and the policy's chunks) are `train.action_space` relative
    privileged_mean: np.ndarray | None = None  # [P] of obs["privileged"], for models with cfg.privileged_dim
    privileged_std: np.ndarray | None = None

    def to_json(self) -> dict:
        out = {k: np.asarray(v, np.float64).tolist() for k, v in self._asdict().items()
               if k != "relative_actions" and v is not None}
        return {**out, "relative_actions": bool(self.relative_actions)}

    @property
    def per_step(self) -> bool:
        """The action stats are per chunk step (`[H, 14]`), not per dimension (`[14]`)."""
        return np.ndim(self.action_mean) == 2

    @classmethod
    def from_json(cls, d: dict) -> "NormStats":
        arrays = {k: np.asarray(d[k], np.float32) for k in cls._fields if k != "relative_actions" and k in d}
        return cls(**arrays, relative_actions=bool(d.get("relative_actions", False)))


def compute_stats(state: np.ndarray, action: np.ndarray, relative_actions: bool = False,
                  privileged: np.ndarray | None = None, per_step: bool = False) -> NormStats:
    """Stats over all leading axes of `state` [..., 14] and `action` [..., 14] (valid frames only), and of
    `privileged` [..., P] when given.

    With `relative_actions`, `action` holds relative chunk steps (`train.action_space.to_relative`). With
    `per_step`, `action` is `[frames, H, 14]` (relative chunks) and the action stats are `[H, 14]`, over frames only."""
    def moments(x, keep=1, floor=STD_FLOOR):
        x = np.asarray(x, np.float64).reshape(-1, *x.shape[x.ndim - keep:])
        return x.mean(0).astype(np.float32), np.maximum(x.std(0), floor).astype(np.float32)
    if per_step and not (relative_actions and np.ndim(action) == 3):
        raise ValueError(f"per-chunk-step action stats need relative chunks [frames, H, 14] (got "
                         f"{'relative' if relative_actions else 'absolute'} actions of shape {np.shape(action)}): "
                         "absolute targets are one distribution at every chunk step")
    sm, ss = moments(state)
    am, ast = moments(action, keep=2, floor=STEP_STD_FLOOR) if per_step else moments(action)
    pm, ps = moments(privileged) if privileged is not None else (None, None)
    bad = [n for n, v in (("state", (sm, ss)), ("action", (am, ast)), ("privileged", (pm, ps)))
           if v[0] is not None and not (np.isfinite(v[0]).all() and np.isfinite(v[1]).all())]
    if bad:
        raise ValueError(f"normalization stats of {bad} are not finite: the data holds NaN or inf")
    return NormStats(state_mean=sm, state_std=ss, action_mean=am, action_std=ast, relative_actions=relative_actions,
                     privileged_mean=pm, privileged_std=ps)


def action_stats(stats: NormStats, steps: int):
    """`(mean, std)` of the actions for a chunk of its first `steps` steps `[..., steps, 14]`: the per-step stats'
    first `steps` rows, or the per-dimension ones as they are."""
    if not stats.per_step:
        return stats.action_mean, stats.action_std
    if steps > len(stats.action_mean):
        raise ValueError(f"a chunk of {steps} steps: the per-step action stats cover {len(stats.action_mean)}")
    return stats.action_mean[:steps], stats.action_std[:steps]


def normalize(x, mean, std):
    return (x - mean) / std


def denormalize(x, mean, std):
    return x * std + mean
