"""VTLA-like baseline (Zhang et al. 2025; paper Table 1): visuo-tactile images as extra tokens of the VLM.

The slow stream (the VLM stand-in, `slow_stream.slow_tokens`) reads the camera images, the instruction and the four
pads' visuo-tactile images: each pad's image is cut into `vt_patch` patches and embedded by a small tactile ViT
(the paper's "additional ViT", one transformer block per pad) into tokens of the slow width, appended after the
text. The backbone attends over all of them; the action expert reads the result through the SlowCache with the
state token as its query (the vanilla query: no gate, no query switch) and samples the chunk by flow matching.

No dual stream: touch enters where the images do, so each control tick recomputes the whole model. `slow_stream`
only keeps the slow inputs (its "cache"), and `fast_stream` runs the VLM on them with that tick's touch. The
params under "slow", "cache_projection", "state_encoder" and "expert" have AT-VLA's names and shapes, so a
pretrained VLM stand-in loads into them (`train.policy.init_from_pretrained`).

    params = vtla.init(key, cfg)                                        # cfg.variant == "VTLA"
    cache = vtla.slow_stream(params, obs_slow, cfg)                     # the slow inputs
    actions, touch = vtla.fast_stream(params, cache, obs_fast, key, cfg)  # [B, H, 14], [B] (ones)
    total, metrics = vtla.loss(params, batch, key, cfg)
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from atvla_jax import observations
from atvla_jax.action_expert import init_action_expert
from atvla_jax.baselines import common
from atvla_jax.config import COMPUTE, Compute, Config
from atvla_jax.input_faults import slow_faults, zero_nonfinite
from atvla_jax.layers import dense, init_dense, init_embedding, init_layer_norm, layer_norm
from atvla_jax.slow_cache import SlowCache, cache_projection, init_cache_projection
from atvla_jax.slow_stream import init_slow_stream, slow_tokens
from atvla_jax.state_encoder import init_state_encoder, state_encoder
from atvla_jax.transformer_block import init_transformer_stack, transformer_stack
from atvla_jax.vision_encoder import patchify

TACTILE_VIT_LAYERS = 1


def _check(cfg: Config) -> None:
    if cfg.variant != "VTLA":
        raise ValueError(f"atvla_jax.baselines.vtla computes variant 'VTLA', got {cfg.variant!r}")


def init_tactile_vit(key, cfg: Config) -> dict:
    """Patch embedding of each pad's vt_image, patch and pad embeddings, a transformer block per pad, a norm."""
    kp, kpos, kpad, kvit = jax.random.split(key, 4)
    d, n = cfg.slow_width, (cfg.vt_image_size // cfg.vt_patch) ** 2
    return {
        "patch_embed": init_dense(kp, cfg.vt_patch**2 * 3, d),
        "position": init_embedding(kpos, n, d),
        "pad": init_embedding(kpad, cfg.n_pads, d),  # which pad (and that a token is touch, not a camera)
        "vit": init_transformer_stack(kvit, TACTILE_VIT_LAYERS, d, cfg.slow_heads, cfg.slow_kv_heads, cfg.slow_head_dim,
                                      cfg.mlp_ratio),
        "norm": init_layer_norm(d),
    }


def tactile_tokens(params: dict, vt_image: jax.Array, cfg: Config, *, compute: Compute = COMPUTE) -> jax.Array:
    """Visuo-tactile images `[B, P, h, w, 3]` in [0, 1] -> tokens `[B, P * n, slow_width]` (n patches per pad)."""
    dtype = jnp.dtype(compute.dtype)
    x = dense(params["patch_embed"], patchify(vt_image.astype(dtype) * 2.0 - 1.0, cfg.vt_patch))  # [B, P, n, D]
    x = x + params["position"].astype(dtype) + params["pad"].astype(dtype)[None, :, None]
    b, p, n, d = x.shape
    x = transformer_stack(params["vit"], x.reshape(b * p, n, d), None, cfg.slow_kv_heads, compute.slow_attention)
    return layer_norm(params["norm"], x).reshape(b, p * n, d)


def init(key, cfg: Config) -> dict:
    """Random f32 params of the VTLA-like policy."""
    _check(cfg)
    ks, kc, kst, ke, kt = jax.random.split(key, 5)
    return {
        "slow": init_slow_stream(ks, cfg),
        "cache_projection": init_cache_projection(kc, cfg),
        "state_encoder": init_state_encoder(kst, cfg),
        "expert": init_action_expert(ke, cfg),
        "tactile_vit": init_tactile_vit(kt, cfg),
    }


def slow_stream(params: dict, obs_slow: dict, cfg: Config, *, compute: Compute = COMPUTE) -> dict:
    """The slow inputs `{"images", "instruction"}`, kept for the fast calls (VTLA has a single stream)."""
    return observations.select_slow(obs_slow)


def condition(params: dict, cache: dict, obs_fast: dict, cfg: Config, *, compute: Compute = COMPUTE
              ) -> tuple[jax.Array, SlowCache]:
    """The VLM over [image, text, tactile tokens] -> (state token `[B, D]`, SlowCache over all of them)."""
    _check(cfg)
    with jax.named_scope("tactile_vit"):
        touch = tactile_tokens(params["tactile_vit"], zero_nonfinite(obs_fast["tactile"]["vt_image"]), cfg,
                               compute=compute)
    tokens, mask = slow_tokens(params["slow"], cache, cfg, extra_tokens=touch, compute=compute)
    slow = cache_projection(params["cache_projection"], tokens, mask)._replace(faults=slow_faults(cache, cfg))
    state = state_encoder(params["state_encoder"], obs_fast["state"], cfg, obs_fast.get("privileged"), compute=compute)
    return state, slow


def fast_stream(params: dict, cache: dict, obs_fast: dict, key, cfg: Config, *, compute: Compute = COMPUTE):
    """Slow inputs (`slow_stream`) + `{"state": [B, 14], "tactile": {"vt_image": [B, 4, h, w, 3]}}` ->
    (actions `[B, H, 14]`, `[B]` ones)."""
    return common.fast_stream(condition, params, cache, obs_fast, key, cfg, compute=compute)


def loss(params: dict, batch: dict, key, cfg: Config, *, compute: Compute = COMPUTE):
    """(L_a, metrics) on a training batch; pure, jit it in the train step."""
    return common.loss(slow_stream, condition, params, batch, key, cfg, compute=compute)
