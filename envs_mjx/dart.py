"""Noise injection for scripted demos (DART: Laskey et al. 2017, "DART: Noise Injection for Robust Imitation Learning").

The env executes the oracle's command plus a smooth random offset on each arm's position; the frame records the
oracle's clean command as the action. A policy trained on such demos sees states off the oracle's path (a gripper
a centimetre or two from where the oracle would have it, its wrist camera showing the object off-centre), each
labelled with the oracle's way back. Clean demos never show those states, and they are the ones a policy that
misjudges an object's position by a few cm is in (issue 12: pick_place's reach misses, docs/results.md).

The offset, per arm on x, y, z: an Ornstein-Uhlenbeck process `n_{t+1} = rho n_t + sqrt(1 - rho^2) sigma eps_t`
(stationary std `sigma` metres, correlation time `1 / (1 - rho)` control steps), times `1 - g`, g the oracle's
grip command of that arm (1 = closed), so it fades while a gripper closes and holds. With `near` > 0 (a "reach-only"
DART) it also fades with each arm's distance to the target it reaches (`reach_fade`: `obs["privileged"]`, whole
beyond 2 `near`, gone within `near`), so the grasps and what follows them are the oracle's own: a grip-faded offset
displaces the grasp itself, and policies trained on those demos lose the contact phases (docs/results.md, the
twenty-third session). The noise key is folded from the env's own rng at reset: a demo depends only on its reset
key, as clean demos do.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs_mjx.env import ACTION_DIM, ARM_AXES, GRIP_DIMS
from envs_mjx.rollout import Controller, scripted_policy

POSITION_DIMS = tuple(i for i, axis in enumerate(ARM_AXES * 2) if axis in ("x", "y", "z"))  # (0, 1, 2, 7, 8, 9)
_NOISE_SALT = 0xDA27


class ActionNoise(NamedTuple):
    """The executed offset's stationary std `sigma` (m), its per-step correlation `rho` in [0, 1), and `near` (m;
    0: off): the distance to an arm's target within which its offset is gone (`reach_fade`)."""

    sigma: float = 0.01
    rho: float = 0.9
    near: float = 0.0

    def check(self) -> "ActionNoise":
        if not (self.sigma >= 0 and self.sigma == self.sigma):
            raise ValueError(f"action noise sigma={self.sigma!r}: expected metres >= 0")
        if not 0 <= self.rho < 1:
            raise ValueError(f"action noise rho={self.rho!r}: expected a correlation in [0, 1)")
        if not (self.near >= 0 and self.near == self.near):
            raise ValueError(f"action noise near={self.near!r}: expected metres >= 0 (0: faded by the grip only)")
        return self


def reach_fade(clean_action: jax.Array, privileged: jax.Array, near: float, two_arms: bool) -> jax.Array:
    """Per arm `[2]` (left, right): 1 while its commanded position is beyond `2 near` of the target it reaches, 0
    within `near`, linear between. Targets from `obs["privileged"] [8]` (docs/tasks.md): a two-arm task's
    `[left xyz, right xyz, ...]`; a one-arm task's `[xyz, ...]` is the right arm's, and its idle left arm keeps 1."""
    pos = clean_action[jnp.asarray(POSITION_DIMS)].reshape(2, 3)
    target = privileged[:6].reshape(2, 3) if two_arms else jnp.stack([privileged[:3], privileged[:3]])
    fade = jnp.clip((jnp.linalg.norm(pos - target, axis=-1) - near) / near, 0.0, 1.0)
    return fade if two_arms else fade.at[0].set(1.0)


def offset(n: jax.Array, clean_action: jax.Array, fade: jax.Array | None = None) -> jax.Array:
    """The executed offset `[14]`: the OU state `n [6]` (left xyz, right xyz) on the position dims, faded by grip
    (and by `fade [2]` per arm where given: `reach_fade`)."""
    keep = 1.0 - jnp.clip(clean_action[jnp.asarray(GRIP_DIMS)], 0.0, 1.0)  # [2]
    keep = keep if fade is None else keep * fade
    return jnp.zeros((ACTION_DIM,), clean_action.dtype).at[jnp.asarray(POSITION_DIMS)].set(n * jnp.repeat(keep, 3))


def noisy_scripted_controller(env, noise: ActionNoise, blind: bool = False) -> Controller:
    """The task's scripted oracle with `noise` on what is executed; the tick's info is the clean action `[14]`."""
    noise.check()
    init, act = scripted_policy(env, blind)
    keep, fresh = noise.rho, (1.0 - noise.rho**2) ** 0.5 * noise.sigma
    two_arms = noise.near > 0 and env.spec.two_arms

    def init_carry(state):
        key = jax.random.fold_in(state.info["rng"], _NOISE_SALT)
        n0 = noise.sigma * jax.random.normal(jax.random.fold_in(key, 0), (len(POSITION_DIMS),))
        return init(state), n0, key

    def tick(carry, state):
        c, n, key = carry
        action, c = act(c, state)
        key, k = jax.random.split(key)
        fade = reach_fade(action, state.obs["privileged"], noise.near, two_arms) if noise.near > 0 else None
        executed = action + offset(n, action, fade)
        n = keep * n + fresh * jax.random.normal(k, n.shape)
        return executed[None], (c, n, key), action

    return Controller(init_carry, tick)
