"""RDP-like baseline (Xue et al. 2025, Reactive Diffusion Policy; paper Table 1): a flow policy on marker2d reduced by
PCA, a slow latent stream and a fast tactile-conditioned decoder.

- Slow latent stream (cameras and instruction, refreshed at the slow rate): AT-VLA's slow stream and SlowCache
  projection (`slow_stream.slow_stream`), trained from scratch, as RDP has no pretrained VLM.
- Touch: the four pads' marker displacements `[B, 4, 63, 2]`, flattened and projected on the first `PCA_DIMS`
  principal components of the training frames, each scaled to unit variance (`fit_pca`; kept in
  `params["fixed"]["pca"]`, which is never trained: `train.policy.trainable_mask`), then an MLP to a tactile token.
- Fast decoder: the action expert (flow matching) with the state token plus the tactile token as its condition at
  every call (no gate: touch always conditions the actions), attending to the slow latent of an earlier frame. It
  is trained dual-stream (`cfg.dual_stream`: the fast inputs k frames after the slow ones), as RDP's fast decoder
  reacts to touch newer than its slow latent. (Closed loop, `train.evaluate.make_rollout` refreshes the slow stream at
  every tick for a variant without a gate, so there RDP runs 1:1; its 3:1 schedule needs that rule to include it.)

    params = rdp.with_pca(rdp.init(key, cfg), rdp.fit_pca(marker2d_frames))   # cfg.variant == "RDP"
    cache = rdp.slow_stream(params, obs_slow, cfg)                            # SlowCache
    actions, touch = rdp.fast_stream(params, cache, obs_fast, key, cfg)       # [B, H, 14], [B] (ones)
    total, metrics = rdp.loss(params, batch, key, cfg)
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from atvla_jax import observations
from atvla_jax.action_expert import init_action_expert
from atvla_jax.baselines import common
from atvla_jax.config import COMPUTE, Compute, Config
from atvla_jax.input_faults import zero_nonfinite
from atvla_jax.layers import init_mlp, mlp, normal
from atvla_jax.slow_cache import SlowCache, init_cache_projection
from atvla_jax.slow_stream import init_slow_stream
from atvla_jax.slow_stream import slow_stream as _slow_stream
from atvla_jax.state_encoder import init_state_encoder, state_encoder

PCA_DIMS = 16
PCA_MAX_FRAMES = 20_000  # frames the PCA is fitted on (a random subset beyond that)


def _check(cfg: Config) -> None:
    if cfg.variant != "RDP":
        raise ValueError(f"atvla_jax.baselines.rdp computes variant 'RDP', got {cfg.variant!r}")


def _features(cfg: Config) -> int:
    return math.prod(cfg.tactile_shape())


def fit_pca(marker2d: np.ndarray, dims: int = PCA_DIMS, seed: int = 0) -> dict:
    """PCA of marker frames `[N, P, M, 2]` (or `[N, F]`) -> {"mean": [F], "components": [F, dims], "scale": [dims]},
    `scale` = 1 / std of each component (floored), so the reduced touch has unit variance on the training frames."""
    x = np.asarray(marker2d, np.float64).reshape(len(marker2d), -1)
    if len(x) > PCA_MAX_FRAMES:
        x = x[np.random.default_rng(seed).choice(len(x), PCA_MAX_FRAMES, replace=False)]
    mean = x.mean(0)
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    k = min(dims, vt.shape[0])
    components = np.zeros((x.shape[1], dims))
    components[:, :k] = vt[:k].T
    std = np.zeros(dims)
    std[:k] = s[:k] / math.sqrt(max(len(x) - 1, 1))
    return {"mean": mean.astype(np.float32), "components": components.astype(np.float32),
            "scale": (1.0 / np.maximum(std, 1e-3)).astype(np.float32)}


def with_pca(params: dict, pca: dict) -> dict:
    """`params` with the fixed PCA replaced by `pca` (`fit_pca`)."""
    return {**params, "fixed": {"pca": {k: jnp.asarray(v, jnp.float32) for k, v in pca.items()}}}


def init(key, cfg: Config) -> dict:
    """Random f32 params; the PCA is a random projection until `with_pca` puts the fitted one in."""
    _check(cfg)
    ks, kc, kst, ke, kt, kp = jax.random.split(key, 6)
    f = _features(cfg)
    return {
        "slow": init_slow_stream(ks, cfg),
        "cache_projection": init_cache_projection(kc, cfg),
        "state_encoder": init_state_encoder(kst, cfg),
        "expert": init_action_expert(ke, cfg),
        "tactile_encoder": init_mlp(kt, PCA_DIMS, cfg.tactile_hidden, cfg.expert_width),
        "fixed": {"pca": {"mean": jnp.zeros((f,), jnp.float32), "components": normal(kp, (f, PCA_DIMS), f**-0.5),
                          "scale": jnp.ones((PCA_DIMS,), jnp.float32)}},
    }


def reduce_touch(pca: dict, marker2d: jax.Array) -> jax.Array:
    """Marker displacements `[B, P, M, 2]` -> whitened principal components `[B, PCA_DIMS]` (no gradient to the PCA)."""
    pca = jax.lax.stop_gradient(pca)
    x = marker2d.reshape(marker2d.shape[0], -1).astype(jnp.float32) - pca["mean"]
    return jnp.einsum("bf,fk->bk", x, pca["components"]) * pca["scale"]


def slow_stream(params: dict, obs_slow: dict, cfg: Config, *, compute: Compute = COMPUTE) -> SlowCache:
    """Cameras + instruction -> the slow latent (SlowCache, keys/values `[L, B, T, Hkv, Dh]`)."""
    return _slow_stream(params, observations.select_slow(obs_slow), cfg, compute=compute)


def condition(params: dict, cache: SlowCache, obs_fast: dict, cfg: Config, *, compute: Compute = COMPUTE
              ) -> tuple[jax.Array, SlowCache]:
    """State token + tactile token of the reduced markers `[B, D]`, and the slow latent unchanged."""
    _check(cfg)
    with jax.named_scope("tactile_pca"):
        touch = reduce_touch(params["fixed"]["pca"], zero_nonfinite(obs_fast["tactile"]["marker2d"]))
        tactile_token = mlp(params["tactile_encoder"], touch.astype(jnp.dtype(compute.dtype)))
    state_token = state_encoder(params["state_encoder"], obs_fast["state"], cfg, obs_fast.get("privileged"),
                                compute=compute)
    return state_token + tactile_token.astype(state_token.dtype), cache


def fast_stream(params: dict, cache: SlowCache, obs_fast: dict, key, cfg: Config, *, compute: Compute = COMPUTE):
    """Slow latent + `{"state": [B, 14], "tactile": {"marker2d": [B, 4, 63, 2]}}` -> (actions `[B, H, 14]`, `[B]`
    ones)."""
    return common.fast_stream(condition, params, cache, obs_fast, key, cfg, compute=compute)


def loss(params: dict, batch: dict, key, cfg: Config, *, compute: Compute = COMPUTE):
    """(L_a, metrics) on a training batch (fast inputs k frames after the slow ones); pure, jit it in the train step."""
    return common.loss(slow_stream, condition, params, batch, key, cfg, compute=compute)
