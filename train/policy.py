"""The model as train sees it: the one module that names atvla_jax's functions and configs.

Also: picking a variant by (variant, tactile format), initialising a fine-tune from pretrained
weights (new tactile/gate leaves stay fresh), and the trainable mask of a frozen slow stream.
"""
from __future__ import annotations

import dataclasses

import jax
import numpy as np

from atvla_jax import config as model_config_lib
from atvla_jax import policy as model

from train.checkpoint import flatten

Config = model_config_lib.Config
VARIANTS = model_config_lib.VARIANTS
TACTILE_FORMATS = model_config_lib.TACTILE_FORMATS
SLOW_PREFIX = "slow/"  # params["slow"]: vision tower, text embedding, backbone (the VLM stand-in)

__all__ = ["Config", "VARIANTS", "TACTILE_FORMATS", "make_config", "resolve_variant", "config_to_json",
           "init_params", "loss", "slow_stream", "fast_stream", "init_from_pretrained", "trainable_mask"]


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


def make_config(name: str, variant: str = "Ex3", tactile_format: str | None = None, **overrides) -> Config:
    return model_config_lib.get(name, variant=resolve_variant(variant, tactile_format), **overrides)


_BOOLS = {"1": True, "true": True, "yes": True, "0": False, "false": False, "no": False}


def with_overrides(cfg: Config, items) -> Config:
    """`cfg` with "field=value" overrides, each value parsed as the field's type (a bad one names the field)."""
    types = {f.name: type(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    over = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"{item!r}: expected FIELD=VALUE")
        if name not in types:
            raise ValueError(f"{item}: no model config field {name!r}")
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
    """The model config of a checkpoint's JSON (ValueError naming an unknown or out-of-range field)."""
    fields = {f.name for f in dataclasses.fields(Config)}
    unknown = sorted(set(d) - fields)
    if unknown:
        raise ValueError(f"model_config: unknown fields {unknown} (a newer or edited checkpoint?)")
    try:
        return Config(**d)
    except ValueError as e:
        raise ValueError(f"model_config: {e}") from e


_init_jit = jax.jit(model.init, static_argnums=1)  # one compiled init (eager init dispatches ~1000 tiny ops)


def init_params(key, cfg: Config) -> dict:
    """Random f32 params of `cfg` (a nested dict)."""
    return _init_jit(key, cfg)


def loss(params, batch, key, cfg: Config):
    """(scalar loss, metrics dict) of the model on a training batch (docs/interfaces.md)."""
    return model.loss(params, batch, key, cfg)


def slow_stream(params, obs_slow, cfg: Config):
    """SlowCache of `{"images": [B, 3, H, W, 3], "instruction": [B, L]}`."""
    return model.slow_stream(params, obs_slow, cfg)


def fast_stream(params, cache, obs_fast, key, cfg: Config):
    """(actions [B, H, 14] normalized, gate_prob [B]) from state + touch and a SlowCache."""
    return model.fast_stream(params, cache, obs_fast, key, cfg)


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


def trainable_mask(params, freeze_slow: bool):
    """Pytree of Python bools like `params`: False under params["slow"] when `freeze_slow`."""
    flat, treedef = jax.tree_util.tree_flatten_with_path(params)
    flags = [not (freeze_slow and jax.tree_util.keystr(p, simple=True, separator="/").startswith(SLOW_PREFIX))
             for p, _ in flat]
    return jax.tree.unflatten(treedef, flags)
