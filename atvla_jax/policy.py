"""The AT-VLA policy: init, the two separately jitted streams, both in one program (the 1:1 path), the
training loss, and the action expert's cross-attention maps (paper Fig. 3).

    params = policy.init(key, cfg)
    cache = policy.slow_stream(params, obs_slow, cfg)                  # jitted on its own
    actions, gate_prob = policy.fast_stream(params, cache, obs_fast, key, cfg)   # jitted on its own
    actions, gate_prob = policy.policy_apply(params, obs, key, cfg)    # one program; same actions
    total, metrics = policy.loss(params, batch, key, cfg)              # pure; train jits its step

Each takes `compute=config.Compute(...)` (dtype, the Euler loop's form, the expert's kernels; default
`config.COMPUTE`): how the same model runs, which no params or checkpoint depend on.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from atvla_jax import input_faults, observations
from atvla_jax.action_loss import action_loss
from atvla_jax.action_expert import action_expert, init_action_expert, layer_caches, layer_modulation, time_conditioning
from atvla_jax.config import COMPUTE, Compute, Config
from atvla_jax.fast_stream import fast_stream as _fast_stream
from atvla_jax.fast_stream import fast_tokens, query_switch
from atvla_jax.flow_matching import flow_matching_loss, interpolate, sample_time, time_grid  # noqa: F401 (sample_time is public)
from atvla_jax.privileged_probe import init_privileged_probe, privileged_probe, probe_loss
from atvla_jax.slow_cache import SlowCache, cache_projection, init_cache_projection
from atvla_jax.slow_stream import init_slow_stream, slow_tokens
from atvla_jax.slow_stream import slow_stream as _slow_stream
from atvla_jax.state_encoder import init_state_encoder
from atvla_jax.tactile_encoder import init_tactile_encoder
from atvla_jax.tactile_gate import gate_active, gate_loss
from atvla_jax.tactile_gate import init_tactile_gate

__all__ = ["SlowCache", "init", "slow_stream", "fast_stream", "policy_apply", "loss", "cross_attention_maps",
           "image_attention", "cast_params", "param_counts"]


def init(key, cfg: Config) -> dict:
    """Random params (f32) as a nested dict; only the parts the variant uses are created.

    Weights are drawn on the host (see `layers.normal`), the same for one key whether `init` is jitted or not;
    `jax.eval_shape(lambda k: init(k, cfg), key)` gives shapes only.
    """
    ks, kc, kst, ke, kt, kg = jax.random.split(key, 6)
    params = {
        "slow": init_slow_stream(ks, cfg),
        "cache_projection": init_cache_projection(kc, cfg),
        "state_encoder": init_state_encoder(kst, cfg),
        "expert": init_action_expert(ke, cfg),
    }
    if cfg.uses_touch:
        params["tactile_encoder"] = init_tactile_encoder(kt, cfg)
    if cfg.uses_gate:
        params["tactile_gate"] = init_tactile_gate(kg, cfg)
    if cfg.aux_privileged:
        params["privileged_probe"] = init_privileged_probe(jax.random.fold_in(key, 7), cfg, cfg.aux_privileged_dim)
    return params



def cast_params(params: dict, dtype) -> dict:
    """All floating leaves cast to `dtype` (e.g. bf16 weights for serving)."""
    return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, params)


def param_counts(params: dict) -> dict:
    """Parameter counts: total, slow stream (incl. the SlowCache projections), action expert + fast encoders."""
    count = lambda tree: sum(int(x.size) for x in jax.tree.leaves(tree))  # noqa: E731
    slow = count(params["slow"]) + count(params["cache_projection"])
    return {"total": count(params), "slow_stream": slow, "vision": count(params["slow"]["vision"]),
            "fast_stream": count(params) - slow, "action_expert": count(params["expert"])}


# ---- the two streams, each jitted on its own -------------------------------------------------------

def _slow_impl(params, obs_slow, cfg, compute):
    observations.check_params(params, cfg, observations.SLOW_PARTS)
    observations.check_slow(obs_slow, cfg)
    return _slow_stream(params, obs_slow, cfg, compute=compute)


def _fast_impl(params, cache, obs_fast, key, cfg, compute):
    observations.check_params(params, cfg, observations.fast_parts(cfg))
    b = observations.check_fast(obs_fast, cfg)
    observations.check_cache(cache, cfg, b)
    return _fast_stream(params, cache, obs_fast, key, cfg, compute=compute)


def _apply_impl(params, obs_slow, obs_fast, key, cfg, compute):
    observations.check_params(params, cfg, observations.SLOW_PARTS + observations.fast_parts(cfg))
    b = observations.check_slow(obs_slow, cfg)
    observations.check_fast(obs_fast, cfg, batch=b)
    cache = _slow_stream(params, obs_slow, cfg, compute=compute)
    return _fast_stream(params, cache, obs_fast, key, cfg, compute=compute)


slow_stream_jit = jax.jit(_slow_impl, static_argnames=("cfg", "compute"))
fast_stream_jit = jax.jit(_fast_impl, static_argnames=("cfg", "compute"))
policy_apply_jit = jax.jit(_apply_impl, static_argnames=("cfg", "compute"))


# Bad values (NaN pixels, token ids past the vocabulary, NaN touch, ...): the jitted programs flag them per sample
# with a defined behaviour (`input_faults`); these Python entry points raise `ObservationError` for concrete inputs
# (one [B] int32 fetch of the codes, after the call), and return the codes instead with `return_faults=True`.

def _checked(outputs, code, return_faults: bool, inputs: dict, rules: list):
    if return_faults:
        return (*outputs, code)
    if not input_faults.is_traced(code):
        input_faults.raise_if_faulty(code, inputs, rules)
    return outputs


def slow_stream(params: dict, obs: dict, cfg: Config, *, compute: Compute = COMPUTE) -> SlowCache:
    """`{"images": [B, 3, H, W, 3], "instruction": [B, L]}` -> SlowCache (keys/values `[L, B, T, Hkv, Dh]`, and
    `faults [B]`). Concrete inputs with bad values raise `ObservationError`."""
    obs_slow = observations.select_slow(obs)
    cache = slow_stream_jit(params, obs_slow, cfg=cfg, compute=compute)
    if not input_faults.is_traced(cache.faults):
        input_faults.raise_if_faulty(cache.faults, obs_slow, input_faults.slow_rules(cfg))
    return cache


def fast_stream(params: dict, cache: SlowCache, obs: dict, key, cfg: Config, *, compute: Compute = COMPUTE,
                return_faults: bool = False):
    """`{"state": [B, 14], "tactile": {fmt: ...}}` + cache -> (actions `[B, H, 14]`, gate_prob `[B]`), plus the fault
    codes `[B]` with `return_faults` (then nothing raises); otherwise concrete inputs with bad values raise."""
    obs_fast = observations.select_fast(obs, cfg)
    *outputs, code = fast_stream_jit(params, cache, obs_fast, key, cfg=cfg, compute=compute)
    return _checked(tuple(outputs), code, return_faults, obs_fast, input_faults.fast_rules(cfg))


def policy_apply(params: dict, obs: dict, key, cfg: Config, *, compute: Compute = COMPUTE,
                 return_faults: bool = False):
    """The 1:1 path, both streams in one program: one dict with slow and fast fields -> (actions `[B, H, 14]`,
    gate_prob `[B]`) (+ fault codes `[B]` with `return_faults`; otherwise concrete inputs with bad values raise)."""
    obs_slow, obs_fast = observations.select_slow(obs), observations.select_fast(obs, cfg)
    *outputs, code = policy_apply_jit(params, obs_slow, obs_fast, key, cfg=cfg, compute=compute)
    return _checked(tuple(outputs), code, return_faults, {**obs_slow, **obs_fast},
                    input_faults.slow_rules(cfg) + input_faults.fast_rules(cfg))


# ---- training loss ------------------------------------------------------------------------------------

def loss(params: dict, batch: dict, key, cfg: Config, *, compute: Compute = COMPUTE):
    """L = L_a + lambda_1 * L_g (+ cfg.aux_privileged * the privileged probe's loss) on a batch (docs/interfaces.md): slow inputs at frame t, fast inputs,
    target chunk, mask and contact label at frame t + k (the dual-stream offset is in the data).

    Returns (scalar loss, metrics dict of scalars). Pure; call it inside your jitted train step. A batch with a bad
    value (`input_faults.batch_rules`: a NaN input, a contact label outside [0, 1], a NaN target where the mask is
    > 0, ...) gives a NaN loss under jit and raises `ObservationError` when called eagerly on concrete arrays.
    Target slots with action_mask 0 are ignored, NaN or not.
    """
    batch = observations.select_batch(batch, cfg)
    observations.check_params(params, cfg, observations.SLOW_PARTS + observations.fast_parts(cfg) + (
        ("privileged_probe",) if cfg.aux_privileged else ()))
    observations.check_batch(batch, cfg)
    code = input_faults.batch_faults(batch, cfg)
    if not input_faults.is_traced(code):
        input_faults.raise_if_faulty(code, batch, input_faults.batch_rules(cfg), root="batch")
    tokens, token_mask = slow_tokens(params["slow"], batch["slow"], cfg, compute=compute)
    cache = cache_projection(params["cache_projection"], tokens, token_mask)
    state_token, tactile_token, logit = fast_tokens(params, batch["fast"], cfg, compute=compute)
    contact = batch["contact"].astype(jnp.float32)
    active = None
    if cfg.uses_gate:
        active = contact > 0.5 if cfg.train_switch == "label" else gate_active(logit, cfg)
    cond, _ = query_switch(state_token, tactile_token, logit, cfg, active=active)
    l_a = action_loss(params["expert"], cond, cache, batch["actions"], batch["action_mask"], key, cfg,
                      compute=compute)
    metrics = {"action_loss": l_a}
    total = l_a
    if cfg.uses_gate:
        l_g = gate_loss(logit, contact)
        total = l_a + cfg.gate_loss_weight * l_g
        metrics.update(gate_loss=l_g, gate_accuracy=jnp.mean(((logit > 0) == (contact > 0.5)).astype(jnp.float32)),
                       gate_prob=jnp.mean(jax.nn.sigmoid(logit)))
    if cfg.aux_privileged:
        l_p = probe_loss(privileged_probe(params["privileged_probe"], tokens, token_mask), batch["aux_privileged"])
        total = total + cfg.aux_privileged * l_p
        metrics["probe_loss"] = l_p
        if "grounding" in batch:  # co-training: the probe on rendered scenes (train/grounding.py), slow stream only
            g = batch["grounding"]
            g_tokens, g_mask = slow_tokens(params["slow"], g["slow"], cfg, compute=compute)
            l_s = probe_loss(privileged_probe(params["privileged_probe"], g_tokens, g_mask), g["target"])
            total = total + cfg.aux_privileged * l_s
            metrics["grounding_loss"] = l_s
    total = jnp.where(jnp.any(code != 0), jnp.nan, total)  # a faulty sample is never trained on silently
    metrics["loss"] = total
    return total, metrics


# ---- attention maps (paper Fig. 3) ------------------------------------------------------------------

def _maps_impl(params, obs_slow, obs_fast, key, cfg, query=None, compute=COMPUTE):
    observations.check_params(params, cfg, observations.SLOW_PARTS + observations.fast_parts(cfg))
    b = observations.check_slow(obs_slow, cfg)
    observations.check_fast(obs_fast, cfg, batch=b)
    cache = _slow_stream(params, obs_slow, cfg, compute=compute)
    state_token, tactile_token, logit = fast_tokens(params, obs_fast, cfg, compute=compute)
    active = None if query is None else jnp.full((b,), query == "tactile")
    cond, prob = query_switch(state_token, tactile_token, logit, cfg, active=active)
    times = time_grid(cfg, compute)
    block_mod, final_mod = time_conditioning(params["expert"], times, cfg)
    block_mod = layer_modulation(params["expert"], block_mod, compute)
    noise = jax.random.normal(key, (b, cfg.chunk, cfg.action_dim), jnp.float32)
    layers_kv = layer_caches(cache, compute, return_weights=True)

    def step(x, i):
        v, w = action_expert(params["expert"], cond, x, block_mod[i][None], final_mod[i][None], layers_kv,
                             cache.mask, cfg, compute=compute, return_weights=True)
        return x - v / times.shape[0], w

    actions, weights = jax.lax.scan(step, noise, jnp.arange(times.shape[0]))
    return {"weights": weights.mean(0), "mask": cache.mask, "actions": actions, "gate_prob": prob}


cross_attention_maps_jit = jax.jit(_maps_impl, static_argnames=("cfg", "query", "compute"))


def cross_attention_maps(params: dict, obs: dict, key, cfg: Config, query: str | None = None, *,
                         compute: Compute = COMPUTE) -> dict:
    """The action expert's cross-attention over the slow tokens, averaged over the Euler steps.

    Returns {"weights": [L, B, Hq, 1+H, T] (query 0 is the condition token), "mask": [B, T],
    "actions": [B, H, 14], "gate_prob": [B]}; T = image tokens (camera-major, row-major patches) + text. The
    attention is "einsum" whatever `compute` says (only it returns weights).
    `query`: None = the condition token the gate picks (as at inference); "state" / "tactile" force a gated
    variant's condition token to z_S / z_T on every sample (Fig. 3's two queries on the same frames).
    """
    if query not in (None, "state", "tactile"):
        raise ValueError(f"query={query!r}: expected None, 'state' or 'tactile'")
    if query is not None and not cfg.uses_gate:
        raise ValueError(f"query={query!r} forces the gate of a gated variant; {cfg.variant} is {cfg.tactile_mode}")
    return cross_attention_maps_jit(params, observations.select_slow(obs), observations.select_fast(obs, cfg), key,
                                    cfg=cfg, query=query, compute=compute)


def image_attention(weights: jax.Array, cfg: Config, query: int | None = 0) -> jax.Array:
    """Fold `weights [L, B, Hq, S, T]` into per-camera heatmaps `[B, C, h, w]` (mean over layers and heads,
    of query token `query` (0 = the condition token) or of all queries if None)."""
    w = weights.mean(axis=(0, 2))  # [B, S, T]
    w = w[:, query] if query is not None else w.mean(1)
    g = cfg.image_size // cfg.patch_size
    return w[:, : cfg.n_image_tokens].reshape(w.shape[0], cfg.n_cameras, g, g)
