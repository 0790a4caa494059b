"""The policy's action space: absolute 14-D targets (the env's layout) or pose targets relative to the state.

Env actions are absolute targets per arm: 6 pose dims (position, orientation) then the grip command
(`envs_mjx.env`, same layout as the measured state). With `relative_actions`, the policy instead predicts
each chunk step's 12 pose dims minus the measured pose at the chunk's first frame (the state the fast
stream reads); the two grip dims stay absolute (they are open/close commands, not poses). "Hold still"
is then the zero chunk, and the targets span a few cm instead of the whole workspace.

Works on numpy and jax arrays alike. Shapes: actions `[..., H, 14]`, state `[..., 14]`.
"""
from __future__ import annotations

import numpy as np

from envs_mjx.env import ACTION_DIM, GRIP_DIMS  # the robot's layout (the model's `proprio="grip"` reads the same)
from train.normalization import action_stats, denormalize

POSE_MASK = np.ones(ACTION_DIM, np.float32)
POSE_MASK[list(GRIP_DIMS)] = 0.0


def to_relative(actions, state):
    """Absolute chunk `[..., H, 14]` -> relative to `state [..., 14]` (pose dims only)."""
    return actions - (state * POSE_MASK)[..., None, :]


def to_absolute(actions, state):
    """Relative chunk `[..., H, 14]` -> absolute env targets, given the `state [..., 14]` it is relative to."""
    return actions + (state * POSE_MASK)[..., None, :]


def decode(actions, state, stats):
    """The model's normalized chunk `[..., H, 14]` -> absolute env targets, given the raw (unnormalized)
    `state [..., 14]` the fast stream read and the run's `NormStats`."""
    chunk = denormalize(actions, *action_stats(stats, actions.shape[-2]))
    return to_absolute(chunk, state) if stats.relative_actions else chunk
