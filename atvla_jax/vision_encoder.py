"""Vision encoder: patch embedding (linear, or the conv stem) per camera, optional keypoints, an optional ViT tower,
projection, camera embeddings.

Shared weights over cameras; which camera a token came from is told by a learned camera embedding.
With `vit_layers == 0` (the sim configs) the patch embedding maps straight to the slow-stream width. With
`cfg.keypoints = K > 0` each camera's K spatial-softmax keypoints (`spatial_softmax`, `[K, 2]`) are embedded by
one dense map and added to every token of that camera, beside the position embedding.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from atvla_jax.config import COMPUTE, Compute, Config
from atvla_jax.conv_stem import conv_stem, init_conv_stem
from atvla_jax.layers import dense, init_dense, init_embedding, init_layer_norm, init_mlp, layer_norm, mlp
from atvla_jax.spatial_softmax import init_spatial_softmax, spatial_softmax
from atvla_jax.transformer_block import init_transformer_stack, transformer_stack


# Per-channel pixel mean and std of the envs_mjx renders (all cameras, 16 pick_place demos, every 10th frame;
# stamp's are within 0.02), for cfg.image_norm == "standard".
SIM_IMAGE_MEAN = (0.273, 0.265, 0.256)
SIM_IMAGE_STD = (0.098, 0.122, 0.162)


def _tower_width(cfg: Config) -> int:
    return cfg.vit_width if cfg.vit_layers else cfg.slow_width


def init_vision_encoder(key, cfg: Config) -> dict:
    kp, kpos, kcam, kvit, kproj = jax.random.split(key, 5)
    p, d = cfg.patch_size, _tower_width(cfg)
    stem = init_conv_stem(kp, cfg, d) if cfg.vision_stem == "conv" else init_dense(kp, p * p * 3, d)
    params = {
        "stem" if cfg.vision_stem == "conv" else "patch_embed": stem,
        "position": init_embedding(kpos, cfg.tokens_per_camera, d),
        "camera": init_embedding(kcam, cfg.n_cameras, cfg.slow_width),
    }
    if cfg.keypoints:
        kkey, kembed = jax.random.split(jax.random.fold_in(key, 1))  # the other weights stay those of keypoints=0
        params["keypoints"] = init_spatial_softmax(kkey, cfg.keypoints, cfg.keypoint_channels)
        params["keypoint_embed"] = init_dense(kembed, 2 * cfg.keypoints, d)
    if cfg.vit_layers:
        params["vit"] = init_transformer_stack(kvit, cfg.vit_layers, d, cfg.vit_heads, cfg.vit_heads,
                                               d // cfg.vit_heads, cfg.vit_mlp_ratio)
        params["vit_norm"] = init_layer_norm(d)
        params["projector"] = init_mlp(kproj, d, cfg.slow_width, cfg.slow_width)
    return params


def patchify(images: jax.Array, patch: int) -> jax.Array:
    """`[B, C, H, W, 3] -> [B, C, (H/p)*(W/p), p*p*3]` (row-major patches)."""
    b, c, h, w, ch = images.shape
    x = images.reshape(b, c, h // patch, patch, w // patch, patch, ch)
    x = x.transpose(0, 1, 2, 4, 3, 5, 6)
    return x.reshape(b, c, (h // patch) * (w // patch), patch * patch * ch)


def vision_encoder(params: dict, images: jax.Array, cfg: Config, *, compute: Compute = COMPUTE) -> jax.Array:
    """Camera images `[B, C, H, W, 3]` in [0, 1] -> image tokens `[B, C*N, slow_width]`."""
    dtype = jnp.dtype(compute.dtype)
    b, c = images.shape[:2]
    if cfg.image_norm == "standard":
        x = ((images - jnp.asarray(SIM_IMAGE_MEAN)) / jnp.asarray(SIM_IMAGE_STD)).astype(dtype)
    else:
        x = images.astype(dtype) * 2.0 - 1.0
    pixels = x  # [B, C, H, W, 3], scaled
    if cfg.vision_stem == "conv":
        h, w = x.shape[2:4]
        x = conv_stem(params["stem"], x.reshape(b * c, h, w, 3))  # [B*C, H/p, W/p, D]
        x = x.reshape(b, c, cfg.tokens_per_camera, x.shape[-1])
    else:
        x = dense(params["patch_embed"], patchify(x, cfg.patch_size))  # [B, C, N, p*p*3] -> [B, C, N, D]
    x = x + params["position"].astype(dtype)  # [B, C, N, D]
    if cfg.keypoints:
        kp = spatial_softmax(params["keypoints"], pixels.reshape(b * c, *pixels.shape[2:]))  # [B*C, K, 2]
        x = x + dense(params["keypoint_embed"], kp.reshape(b, c, 2 * cfg.keypoints).astype(dtype))[:, :, None, :]
    if cfg.vit_layers:
        n, d = x.shape[2:]
        x = transformer_stack(params["vit"], x.reshape(b * c, n, d), None, cfg.vit_heads, compute.slow_attention)
        x = mlp(params["projector"], layer_norm(params["vit_norm"], x)).reshape(b, c, n, cfg.slow_width)
    x = x + params["camera"].astype(dtype)[None, :, None, :]
    return x.reshape(b, c * cfg.tokens_per_camera, cfg.slow_width)
