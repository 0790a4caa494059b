"""Convolutional stem: a few small 3x3 convolutions instead of the linear patch embedding.

`[N, H, W, 3] -> [N, H/p, W/p, D]`: one stride-1 3x3 conv, then log2(p) stride-2 3x3 convs (each halves
H and W, so every output cell still covers a p x p patch, and the token grid is the one of the linear
patch embedding), GELU between, a 1x1 projection to the tower width D last. Early convolutions see
objects of a few pixels as local edges and colours, which a linear map of a whole 8 x 8 patch has to
learn from scratch for every position inside the patch ("Early convolutions help transformers see
better", Xiao et al. 2021). Channels double at every stride-2 conv, from `cfg.stem_channels`.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from atvla_jax.config import Config
from atvla_jax.layers import init_dense, normal

DIMENSIONS = ("NHWC", "HWIO", "NHWC")


def stem_channels(cfg: Config) -> list[int]:
    """Output channels of each 3x3 conv: `[c, c, 2c, 4c, ...]` (1 + log2(patch) convs)."""
    n_down = cfg.patch_size.bit_length() - 1
    return [cfg.stem_channels] + [cfg.stem_channels * 2**i for i in range(n_down)]


def init_conv_stem(key, cfg: Config, d_out: int) -> dict:
    chans = stem_channels(cfg)
    keys = jax.random.split(key, len(chans) + 1)
    convs, c_in = [], 3
    for k, c in zip(keys[:-1], chans):
        convs.append({"w": normal(k, (3, 3, c_in, c), (9 * c_in) ** -0.5 * 2**0.5),
                      "b": jnp.zeros((c,), jnp.float32)})
        c_in = c
    return {"convs": convs, "proj": init_dense(keys[-1], c_in, d_out)}


def conv_stem(params: dict, x: jax.Array) -> jax.Array:
    """Images `[N, H, W, 3]` (already scaled to [-1, 1]) -> feature grid `[N, H/p, W/p, D]`."""
    for i, conv in enumerate(params["convs"]):
        stride = 1 if i == 0 else 2
        x = jax.lax.conv_general_dilated(x, conv["w"].astype(x.dtype), (stride, stride), "SAME",
                                         dimension_numbers=DIMENSIONS)
        x = jax.nn.gelu(x + conv["b"].astype(x.dtype), approximate=True)
    w = params["proj"]["w"].astype(x.dtype)
    return jnp.tensordot(x, w, axes=1) + params["proj"]["b"].astype(x.dtype)
