"""The model as train sees it: the one module that names atvla_jax's functions and configs.

Also: picking a variant by (variant, tactile format), initialising a fine-tune from pretrained
weights (new tactile/gate leaves stay fresh), and the trainable mask of a frozen slow stream.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np

from atvla_jax import config as model_config_lib
from atvla_jax import policy as model

from train.checkpoint import flatten

Config = model_config_lib.Config
Compute = model_config_lib.Compute
COMPUTE = model_config_lib.COMPUTE
VARIANTS = model_config_lib.VARIANTS
TACTILE_FORMATS = model_config_lib.TACTILE_FORMATS
SLOW_PREFIX = "slow/"  # params["slow"]: vision tower, text embedding, backbone (the VLM stand-in)
FIXED_PREFIX = "fixed/"  # params["fixed"]: constants fitted to data, never trained

__all__ = ["Config", "Compute", "VARIANTS", "TACTILE_FORMATS", "make_config", "resolve_variant", "config_to_json",
           "init_params", "loss", "slow_stream", "fast_stream", "init_from_pretrained", "trainable_mask", "model_of"]


def resolve_variant(variant: str, tactile_format: str | None = None) -> str:
    """The Table-3 variant with `variant`'s components and `tactile_format` (e.g. Ex3 + marker2d -> Ex5)."""
    if variant not in VARIANTS:
        raise ValueError(f"variant {variant!r}: expected one of {sorted(VARIANTS)}")
    v = VARIANTS[variant]
    if tactile_format is None or tactile_format == v.tactile_format or v.tactile_mode == "none":
        return variant
    for name, w in VARIANTS.items():
        if (w.tactile_mode, w.dual_stream, w.tactile_format) == (v.tactile_mode, v.dual_stream, tactile_format):
            return name
    rows = ", ".join(f"{n}={w.tactile_mode}/{w.tactile_format}/{'dual' if w.dual_stream else 'sync'}"
                     for n, w in VARIANTS.items())
    raise ValueError(f"no variant combines {variant}'s components with format {tactile_format!r}; the table has {rows}")


def variant_name(cfg) -> str:
    """The variant as the tables name it: "Ex3", or "Ex3+state" for a gated one whose contact query keeps the state
    token (train.main's --contact-query tactile+state)."""
    return cfg.variant + ("+state" if cfg.tactile_mode == "gated" and cfg.keep_state_in_contact else "")


def make_config(name: str, variant: str = "Ex3", tactile_format: str | None = None, **overrides) -> Config:
    return model_config_lib.get(name, variant=resolve_variant(variant, tactile_format), **overrides)


_BOOLS = {"1": True, "true": True, "yes": True, "0": False, "false": False, "no": False}


def with_overrides(cfg, items):
    """`cfg` (a `Config` or a `Compute`) with "field=value" overrides, each value parsed as the field's type (a bad
    one names the field)."""
    types = {f.name: type(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    what = "model config" if isinstance(cfg, Config) else "compute"
    compute_fields = {f.name for f in dataclasses.fields(Compute)} | set(model_config_lib.LEGACY_COMPUTE)
    over = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"{item!r}: expected FIELD=VALUE")
        if name not in types:
            hint = " (how the model is computed: a compute option, config.Compute)" if (
                isinstance(cfg, Config) and name in compute_fields) else ""
            raise ValueError(f"{item}: no {what} field {name!r}{hint}")
        kind = types[name]
        if kind is bool:
            if value.lower() not in _BOOLS:
                raise ValueError(f"{item}: {name} expects true or false (or 1/0, yes/no), got {value!r}")
            over[name] = _BOOLS[value.lower()]
            continue
        try:
            over[name] = kind(value)
        except ValueError:
            raise ValueError(f"{item}: {name} expects {'an integer' if kind is int else 'a number'}, got {value!r}") from None
    return dataclasses.replace(cfg, **over)


def config_to_json(cfg: Config) -> dict:
    return dataclasses.asdict(cfg)


def config_from_json(d: dict) -> Config:
    """The model config of a checkpoint's JSON (ValueError naming an unknown or out-of-range field). A checkpoint
    from before `Compute` holds the compute options among these fields: they are not the model's and are left out
    (`compute_of_checkpoint` reads them)."""
    d, _ = _split(d)
    fields = {f.name for f in dataclasses.fields(Config)}
    unknown = sorted(set(d) - fields)
    if unknown:
        raise ValueError(f"model_config: unknown fields {unknown} (a newer or edited checkpoint?)")
    try:
        return Config(**d)
    except ValueError as e:
        raise ValueError(f"model_config: {e}") from e


def compute_to_json(compute: Compute) -> dict:
    return dataclasses.asdict(compute)


def compute_of_checkpoint(extra: dict) -> Compute:
    """The compute options a checkpoint was trained with: `extra["compute"]`, or for a checkpoint from before
    `Compute` those its model config held (none: the default). A record of how it ran, never a requirement."""
    if "compute" in extra:
        try:
            return Compute(**extra["compute"])
        except (TypeError, ValueError) as e:
            raise ValueError(f"compute: {e}") from e
    return _split(extra.get("model_config", {}))[1]


def _split(model_config: dict) -> tuple[dict, Compute]:
    try:
        return model_config_lib.split_legacy(model_config)
    except (TypeError, ValueError) as e:
        raise ValueError(f"model_config: {e}") from e


def model_of(cfg: Config):
    """The module that computes `cfg`: `atvla_jax.policy`, or a tactile baseline's (`atvla_jax.baselines`, for the
    variants of `config.BASELINES`); each has `init`, `loss`, `slow_stream` and `fast_stream`."""
    if cfg.is_baseline:
        from atvla_jax import baselines
        return baselines.module(cfg.variant)
    return model


@functools.lru_cache(maxsize=None)
def _init_jit(module):
    return jax.jit(module.init, static_argnums=1)  # one compiled init (eager init dispatches ~1000 tiny ops)


def init_params(key, cfg: Config) -> dict:
    """Random f32 params of `cfg` (a nested dict)."""
    return _init_jit(model_of(cfg))(key, cfg)


def loss(params, batch, key, cfg: Config, compute: Compute = COMPUTE):
    """(scalar loss, metrics dict) of the model on a training batch (docs/interfaces.md)."""
    return model_of(cfg).loss(params, batch, key, cfg, compute=compute)


def slow_stream(params, obs_slow, cfg: Config, compute: Compute = COMPUTE):
    """SlowCache (a baseline: its own cache) of `{"images": [B, 3, H, W, 3], "instruction": [B, L]}`."""
    return model_of(cfg).slow_stream(params, obs_slow, cfg, compute=compute)


def fast_stream(params, cache, obs_fast, key, cfg: Config, compute: Compute = COMPUTE):
    """(actions [B, H, 14] normalized, gate_prob [B]) from state + touch and a SlowCache."""
    return model_of(cfg).fast_stream(params, cache, obs_fast, key, cfg, compute=compute)


def init_from_pretrained(key, cfg: Config, pretrained) -> tuple[dict, dict]:
    """Fresh params of `cfg` with every leaf that also exists (same path, same shape) in `pretrained`
    copied over; returns (params, {"copied": [...], "fresh": [...], "dropped": [...]})."""
    fresh = init_params(key, cfg)
    src = {k: np.asarray(v) for k, v in flatten(pretrained).items()}
    paths, treedef = jax.tree_util.tree_flatten_with_path(fresh)
    leaves, report = [], {"copied": [], "fresh": [], "dropped": []}
    names = [jax.tree_util.keystr(p, simple=True, separator="/") for p, _ in paths]
    for name, (_, leaf) in zip(names, paths):
        if name in src and src[name].shape == leaf.shape:
            leaves.append(jax.numpy.asarray(src[name], leaf.dtype))
            report["copied"].append(name)
        else:
            leaves.append(leaf)
            report["fresh"].append(name)
    report["dropped"] = sorted(set(src) - set(names))
    return jax.tree.unflatten(treedef, leaves), report


def trainable_mask(params, freeze_slow: bool, only: tuple[str, ...] = ()):
    """Pytree of Python bools like `params`: False under params["slow"] when `freeze_slow`, always under
    params["fixed"] (constants fitted to data, e.g. the RDP baseline's PCA), and, when `only` names path prefixes
    (e.g. ("expert/",)), everywhere outside them."""
    flat, treedef = jax.tree_util.tree_flatten_with_path(params)
    names = [jax.tree_util.keystr(p, simple=True, separator="/") for p, _ in flat]
    if only and not any(n.startswith(o) for n in names for o in only):
        raise ValueError(f"train only {list(only)}: no param path starts with them (the top level has "
                         f"{sorted(params)})")
    flags = [not (n.startswith(FIXED_PREFIX) or (freeze_slow and n.startswith(SLOW_PREFIX))
                  or (only and not n.startswith(tuple(only)))) for n in names]
    return jax.tree.unflatten(treedef, flags)
