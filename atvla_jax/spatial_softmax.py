"""Spatial-softmax keypoints: where each of K learned features is in a camera image, to sub-pixel precision.

`[N, H, W, 3] -> [N, K, 2]`: a 3x3 conv + GELU at the image's full resolution, a 1x1 conv to K heat maps, a
softmax over the H x W positions of each map (temperature learned per map), and the expected pixel-centre
coordinate under it, (x, y) in [-1, 1] (x along the width, y down the rows): the spatial soft-argmax of deep
spatial autoencoders (Finn et al. 2016) and of the image encoders of robomimic and Diffusion Policy.

Why the vision path has it (issue 12, `cfg.keypoints`): pick_place's policy misses its object by 3-4 cm on new
layouts, as far as the privileged probe's readout of the object is off, while given the true pose the same
demos generalize. A patch token says *what* is in an 8 x 8 patch; where inside it, and where across layouts,
the transformer must learn per position. A keypoint is a weighted mean over pixel centres, so it moves
continuously as an object moves by a fraction of a pixel, and the same filter finds the object anywhere in
the image (the conv is translation-equivariant): the readout is built to transfer to layouts it has not seen.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from atvla_jax.conv_stem import DIMENSIONS
from atvla_jax.layers import init_dense, normal


def init_spatial_softmax(key, n_keypoints: int, channels: int) -> dict:
    kc, kh = jax.random.split(key)
    return {"conv": {"w": normal(kc, (3, 3, 3, channels), (27.0 ** -0.5) * 2**0.5),
                     "b": jnp.zeros((channels,), jnp.float32)},
            "heat": init_dense(kh, channels, n_keypoints),
            "log_temperature": jnp.zeros((n_keypoints,), jnp.float32)}


def pixel_centres(h: int, w: int) -> tuple[jax.Array, jax.Array]:
    """Coordinates of the pixel centres in [-1, 1]: `x [W]` along the width, `y [H]` down the rows."""
    return ((jnp.arange(w) + 0.5) / w * 2.0 - 1.0), ((jnp.arange(h) + 0.5) / h * 2.0 - 1.0)


def soft_argmax(heat: jax.Array, temperature: jax.Array) -> jax.Array:
    """Heat maps `[N, H, W, K]`, temperature `[K]` -> expected coordinates `[N, K, 2]` ((x, y) in [-1, 1])."""
    n, h, w, k = heat.shape
    p = jax.nn.softmax((heat / temperature).reshape(n, h * w, k).astype(jnp.float32), axis=1).reshape(n, h, w, k)
    xs, ys = pixel_centres(h, w)
    x = jnp.einsum("nhwk,w->nk", p, xs)
    y = jnp.einsum("nhwk,h->nk", p, ys)
    return jnp.stack([x, y], axis=-1)


def spatial_softmax(params: dict, images: jax.Array) -> jax.Array:
    """Images `[N, H, W, 3]` (already scaled) -> keypoints `[N, K, 2]` (f32, in [-1, 1])."""
    conv = params["conv"]
    x = jax.lax.conv_general_dilated(images, conv["w"].astype(images.dtype), (1, 1), "SAME",
                                     dimension_numbers=DIMENSIONS)
    x = jax.nn.gelu(x + conv["b"].astype(x.dtype), approximate=True)
    w = params["heat"]["w"].astype(x.dtype)
    heat = jnp.tensordot(x, w, axes=1) + params["heat"]["b"].astype(x.dtype)  # [N, H, W, K]
    return soft_argmax(heat, jnp.exp(params["log_temperature"]))
