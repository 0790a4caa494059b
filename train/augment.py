"""Training-time augmentations against the copycat shortcut: random image shift, state noise and dropout.

A behaviour-cloning policy that sees its own proprioception can copy the previous action from the state
and ignore its cameras. Random shifts (DrQ, Kostrikov et al. 2020; Diffusion Policy, Chi et al. 2023)
make the images worth reading; noise on the state and dropping it per sample make the state a worse
crutch. All of it runs on device inside the jitted train step, on the float batch of `to_model_batch`.
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

Augment = Callable[[jax.Array, dict], dict]  # (key, model batch) -> model batch


def random_shift(key, images: jax.Array, pad: int) -> jax.Array:
    """Each camera image of `images` [B, C, H, W, 3] shifted by up to `pad` pixels each way.

    The image is edge-padded by `pad` and an H x W window is cropped at an offset drawn uniformly in
    {0..2 pad}^2, independently per sample and camera; pad 0 returns `images` unchanged.
    """
    if pad <= 0:
        return images
    b, c, h, w, ch = images.shape
    flat = images.reshape(b * c, h, w, ch)
    padded = jnp.pad(flat, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")  # [B*C, H+2p, W+2p, 3]
    offsets = jax.random.randint(key, (b * c, 2), 0, 2 * pad + 1)                   # [B*C, (dy, dx)]
    crop = lambda img, off: jax.lax.dynamic_slice(img, (off[0], off[1], 0), (h, w, ch))
    return jax.vmap(crop)(padded, offsets).reshape(images.shape)


def state_noise(key, state: jax.Array, std: float) -> jax.Array:
    """`state` [B, D] (normalized) plus Gaussian noise of standard deviation `std`."""
    if std <= 0:
        return state
    return state + std * jax.random.normal(key, state.shape, state.dtype)


def state_dropout(key, state: jax.Array, rate: float) -> jax.Array:
    """`state` [B, D] (normalized) with each sample's whole state zeroed (= the mean state) with p = `rate`."""
    if rate <= 0:
        return state
    keep = jax.random.bernoulli(key, 1.0 - rate, state.shape[:1])  # [B]
    return jnp.where(keep[:, None], state, jnp.zeros_like(state))


def make_augment(*, shift: int = 0, noise: float = 0.0, dropout: float = 0.0) -> Augment | None:
    """The augmentation of a model batch with these settings, or None when all are off (the step is then
    bit-for-bit the unaugmented one: no rng is drawn for it)."""
    if shift <= 0 and noise <= 0 and dropout <= 0:
        return None
    if not 0.0 <= dropout < 1.0:
        raise ValueError(f"state dropout {dropout}: expected a probability in [0, 1)")

    def augment(key, batch: dict) -> dict:
        k_shift, k_noise, k_drop = jax.random.split(key, 3)
        slow, fast = dict(batch["slow"]), dict(batch["fast"])
        if shift > 0 and "images" in slow:
            slow["images"] = random_shift(k_shift, slow["images"], shift)
        if "state" in fast:
            fast["state"] = state_dropout(k_drop, state_noise(k_noise, fast["state"], noise), dropout)
        return {**batch, "slow": slow, "fast": fast}

    return augment
