"""Tactile encoders: one per format, from one small spec table, each producing one tactile token z_T.

force6d `[B, 4, 6]` and marker2d `[B, 4, 63, 2]` are flattened after a fixed symmetric-log squash (raw
newtons / millimetres span orders of magnitude); vt_image `[B, 4, h, w, 3]` goes through a per-pad patch
convolution (stride = kernel = `vt_patch`) first. All then share the same MLP head to the expert width.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from atvla_jax.config import COMPUTE, Compute, Config
from atvla_jax.layers import dense, init_dense, init_mlp, mlp
from atvla_jax.vision_encoder import patchify

VT_CHANNELS = 16  # channels of the vt_image patch convolution


def _symlog(x):
    return jnp.sign(x) * jnp.log1p(jnp.abs(x))


def _flat_features(params, x, cfg):
    return _symlog(x).reshape(x.shape[0], -1)


def _vt_features(params, x, cfg):
    pads = patchify(x * 2.0 - 1.0, cfg.vt_patch)  # [B, P, n_patches, p*p*3]
    h = jax.nn.gelu(dense(params["patch_conv"], pads), approximate=True)  # [B, P, n_patches, C]
    return h.reshape(x.shape[0], -1)


def _vt_init(key, cfg):
    return {"patch_conv": init_dense(key, cfg.vt_patch**2 * 3, VT_CHANNELS)}


def _vt_dim(cfg):
    return cfg.n_pads * (cfg.vt_image_size // cfg.vt_patch) ** 2 * VT_CHANNELS


# format -> (init of its featurizer params, featurizer, feature width)
SPECS = {
    "force6d": (lambda key, cfg: {}, _flat_features, lambda cfg: math.prod(cfg.tactile_shape())),
    "marker2d": (lambda key, cfg: {}, _flat_features, lambda cfg: math.prod(cfg.tactile_shape())),
    "vt_image": (_vt_init, _vt_features, _vt_dim),
}


def init_tactile_encoder(key, cfg: Config) -> dict:
    init_feat, _, feat_dim = SPECS[cfg.tactile_format]
    kf, km = jax.random.split(key)
    return {
        "features": init_feat(kf, cfg),
        "head": init_mlp(km, feat_dim(cfg), cfg.tactile_hidden, cfg.expert_width),
    }


def tactile_encoder(params: dict, touch: jax.Array, cfg: Config, *, compute: Compute = COMPUTE) -> jax.Array:
    """`obs["tactile"][cfg.tactile_format]` `[B, P, ...]` -> tactile token `[B, D_expert]`."""
    _, features, _ = SPECS[cfg.tactile_format]
    x = features(params["features"], touch.astype(jnp.dtype(compute.dtype)), cfg)
    return mlp(params["head"], x)
