"""Checks of the observation dicts and the training batch (docs/interfaces.md), naming the bad field.

`select_*` run in Python on every call (they trim a dict to what the config reads, so unused tactile
formats are never transferred); `check_*` run inside the jitted functions, i.e. once per trace: a new
shape retraces and is checked before anything is compiled.
"""
from __future__ import annotations

import jax.numpy as jnp

from atvla_jax.config import Config
from atvla_jax.slow_cache import HeadMajorCache


class ObservationError(ValueError):
    """An observation or batch field is missing or has the wrong shape or dtype."""


def _get(tree, path: tuple[str, ...], where: str):
    node = tree
    for i, name in enumerate(path):
        if not isinstance(node, dict) or name not in node:
            field = where + "".join(f"[{p!r}]" for p in path[: i + 1])
            raise ObservationError(f"missing field {field}")
        node = node[name]
    return node


def select_slow(obs: dict, where: str = "obs") -> dict:
    return {"images": _get(obs, ("images",), where), "instruction": _get(obs, ("instruction",), where)}


def select_fast(obs: dict, cfg: Config, where: str = "obs") -> dict:
    out = {"state": _get(obs, ("state",), where)}
    if cfg.privileged_dim:
        out["privileged"] = _get(obs, ("privileged",), where)
    if cfg.uses_touch:
        out["tactile"] = {cfg.tactile_format: _get(obs, ("tactile", cfg.tactile_format), where)}
    return out


def select_batch(batch: dict, cfg: Config) -> dict:
    return {
        "slow": select_slow(_get(batch, ("slow",), "batch"), "batch['slow']"),
        "fast": select_fast(_get(batch, ("fast",), "batch"), cfg, "batch['fast']"),
        "actions": _get(batch, ("actions",), "batch"),
        "action_mask": _get(batch, ("action_mask",), "batch"),
        "contact": _get(batch, ("contact",), "batch"),
        **({"aux_privileged": _get(batch, ("aux_privileged",), "batch")} if cfg.aux_privileged else {}),
        **({"grounding": {"slow": select_slow(batch["grounding"]["slow"], "batch['grounding']['slow']"),
                          "target": batch["grounding"]["target"]}}
           if cfg.aux_privileged and "grounding" in batch else {}),
    }


def _check(x, field: str, expected: tuple, batch: int | None, *, integer: bool | None = False) -> int:
    """Check `x.shape == (B, *expected)` (None in `expected` = any size) and the dtype kind
    (`integer`: True = integer, False = float, None = any); return B."""
    shape = tuple(getattr(x, "shape", ()))
    want = "[B, " + ", ".join("*" if e is None else str(e) for e in expected) + "]"
    ok = len(shape) == 1 + len(expected) and all(e is None or e == s for e, s in zip(expected, shape[1:]))
    if ok and shape[0] < 1:
        raise ObservationError(f"{field}: batch size 0: expected at least 1 sample")
    if ok and batch is not None and shape[0] != batch:
        raise ObservationError(f"{field}: batch size {shape[0]} != {batch} of the other fields")
    if not ok:
        raise ObservationError(f"{field}: expected shape {want}, got {list(shape)}")
    is_int = jnp.issubdtype(x.dtype, jnp.integer)
    if integer is not None and integer != is_int:
        raise ObservationError(f"{field}: expected {'an integer' if integer else 'a float'} dtype, got {x.dtype}")
    return shape[0]


def check_slow(obs: dict, cfg: Config, where: str = "obs", batch: int | None = None) -> int:
    s = cfg.image_size
    b = _check(obs["images"], f"{where}['images']", (cfg.n_cameras, s, s, 3), batch)
    _check(obs["instruction"], f"{where}['instruction']", (None,), b, integer=True)
    length = obs["instruction"].shape[1]
    if length > cfg.max_text_tokens:
        raise ObservationError(f"{where}['instruction']: length {length} > max_text_tokens={cfg.max_text_tokens}")
    return b


def check_fast(obs: dict, cfg: Config, where: str = "obs", batch: int | None = None) -> int:
    b = _check(obs["state"], f"{where}['state']", (cfg.state_dim,), batch)
    if cfg.privileged_dim:
        _check(obs["privileged"], f"{where}['privileged']", (cfg.privileged_dim,), b)
    if cfg.uses_touch:
        fmt = cfg.tactile_format
        _check(obs["tactile"][fmt], f"{where}['tactile'][{fmt!r}]", cfg.tactile_shape(), b)
    return b


def check_cache(cache, cfg: Config, batch: int) -> None:
    """A SlowCache (`[L, B, T, Hkv, Dh]` keys and values) or a HeadMajorCache (keys `[L, B, Hkv, Dh, T]`, values
    `[L, B, Hkv, T, Dh]`) of `batch` samples, with its mask `[B, T]`."""
    l, hkv, dh = cfg.expert_layers, cfg.expert_kv_heads, cfg.expert_head_dim  # None below: T, any length
    head_major = isinstance(cache, HeadMajorCache)
    wants = {"keys": (l, batch, hkv, dh, None), "values": (l, batch, hkv, None, dh)} if head_major else \
        {"keys": (l, batch, None, hkv, dh), "values": (l, batch, None, hkv, dh)}
    for name, want in wants.items():
        shape = getattr(cache, name).shape
        if len(shape) != 5 or any(w is not None and w != s for w, s in zip(want, shape)):
            text = ", ".join(["T" if w is None else str(w) for w in want[2:]])
            raise ObservationError(f"cache.{name}: expected shape [L={l}, B={batch}, {text}], got {list(shape)}")
    t = cache.keys.shape[wants["keys"].index(None)]
    if cache.mask.shape != (batch, t):
        raise ObservationError(f"cache.mask: expected shape [{batch}, {t}], got {list(cache.mask.shape)}")
    if cache.faults is not None and tuple(cache.faults.shape) != (batch,):
        raise ObservationError(f"cache.faults: expected shape [{batch}], got {list(cache.faults.shape)}")


def check_batch(batch: dict, cfg: Config) -> int:
    b = check_slow(batch["slow"], cfg, "batch['slow']")
    check_fast(batch["fast"], cfg, "batch['fast']", b)
    _check(batch["actions"], "batch['actions']", (cfg.chunk, cfg.action_dim), b)
    _check(batch["action_mask"], "batch['action_mask']", (cfg.chunk,), b, integer=None)
    _check(batch["contact"], "batch['contact']", (), b, integer=None)
    if cfg.aux_privileged:
        _check(batch["aux_privileged"], "batch['aux_privileged']", (cfg.aux_privileged_dim,), b)
    return b


def check_params(params, cfg: Config, parts: tuple[str, ...]) -> None:
    """Raise unless `params` holds every top-level part in `parts` (e.g. params of an Ex0 checkpoint given to a
    config that reads touch)."""
    have = sorted(params) if isinstance(params, dict) else []
    missing = [p for p in parts if p not in have]
    if missing:
        raise ObservationError(f"params have no {missing} (they have {have}); variant {cfg.variant} "
                               f"({cfg.tactile_mode} touch) needs {list(parts)}: params of another variant? "
                               "train.policy.init_from_pretrained builds a variant's params from another's")


def fast_parts(cfg: Config) -> tuple[str, ...]:
    """The top-level params the fast stream reads."""
    return ("state_encoder", "expert") + (("tactile_encoder",) if cfg.uses_touch else ()) + (
        ("tactile_gate",) if cfg.uses_gate else ())


SLOW_PARTS = ("slow", "cache_projection")
