"""Checkpoints: a pytree saved as `.npz` of flattened key paths plus a JSON sidecar.

Layout of one checkpoint folder `DIR/step_000123/`:
- `arrays.npz`: one entry per leaf, named by its key path (`params/slow/blocks/0/attn/qkv`).
- `meta.json`: `{"format": 1, "step": ..., "sha256": <of arrays.npz>, "leaves": {path: [shape, dtype]},
  "extra": {...}, "meta_sha256": ...}` where `extra` holds the configs, tokenizer and normalization stats (plain
  JSON) and `meta_sha256` is the sha256 of the rest of meta.json (`meta_hash`: canonical JSON, so re-indenting the
  file changes nothing, editing a value does).
Writes go to a temporary folder renamed into place, so a crash never leaves a half checkpoint under
the final name. Saving refuses a negative step and non-finite values. Reading checks both hashes, the fields of
meta.json (a missing one is named, `extra` included: `meta["extra"]["norm_stats"]` of a checkpoint without it
raises `CheckpointError`), that the normalization stats are finite with std > 0 and that every float array is
finite; restoring checks the key set and every shape and dtype against a template pytree. Each raises
`CheckpointError` naming what is wrong. A checkpoint written before `meta_sha256` existed (the shipped
`checkpoints/vanilla_sim_small`) still loads: all those checks run, but an edit of its meta.json that stays
within them cannot be detected.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from typing import Any

import jax
import numpy as np

FORMAT = 1
_STEP_DIR = re.compile(r"^step_(\d+)$")


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt, or does not match what the caller expects."""


def flatten(tree) -> dict[str, Any]:
    """{"a/b/0/c": leaf} for every leaf of `tree` (dict keys, sequence indices, NamedTuple fields)."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {jax.tree_util.keystr(path, simple=True, separator="/"): leaf for path, leaf in flat}


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def meta_hash(meta: dict) -> str:
    """sha256 of meta.json's content without its own `meta_sha256` (canonical JSON: sorted keys, no spaces)."""
    rest = {k: v for k, v in meta.items() if k != "meta_sha256"}
    return hashlib.sha256(json.dumps(rest, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _nonfinite_leaves(arrays: dict[str, np.ndarray]) -> list[str]:
    return [k for k, v in arrays.items() if np.issubdtype(v.dtype, np.inexact) and not np.isfinite(v).all()]


def save(directory: str, step: int, tree, extra: dict | None = None) -> str:
    """Write `tree` (device or host arrays) as checkpoint `directory/step_<step>`; returns its path.

    Refuses (ValueError, nothing written) a step that is not an integer >= 0 (`latest` would never find it) and
    a tree with a NaN or inf anywhere."""
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 0:
        raise ValueError(f"checkpoint.save: step={step!r}: expected an integer >= 0")
    arrays = {k: np.asarray(v) for k, v in flatten(jax.device_get(tree)).items()}
    bad = _nonfinite_leaves(arrays)
    if bad:
        raise ValueError(f"checkpoint.save: refusing to save step {step}: non-finite values in {len(bad)} leaves "
                         f"({', '.join(bad[:8])}{' ...' if len(bad) > 8 else ''})")
    final = os.path.join(directory, f"step_{step:07d}")
    tmp = final + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    np.savez(os.path.join(tmp, "arrays.npz"), **arrays)
    meta = {
        "format": FORMAT,
        "step": int(step),
        "sha256": _sha256(os.path.join(tmp, "arrays.npz")),
        "leaves": {k: [list(v.shape), str(v.dtype)] for k, v in arrays.items()},
        "extra": extra or {},
    }
    meta["meta_sha256"] = meta_hash(meta)
    with open(os.path.join(tmp, "meta.json"), "w") as f:
        json.dump(meta, f, indent=1)
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    return final


def latest(directory: str) -> str | None:
    """Path of the highest-step complete checkpoint under `directory`, or None."""
    if not os.path.isdir(directory):
        return None
    steps = [(int(m.group(1)), name) for name in os.listdir(directory) if (m := _STEP_DIR.match(name))]
    return os.path.join(directory, max(steps)[1]) if steps else None


def resolve(path: str) -> str | None:
    """The checkpoint a model path names: `path` itself when it holds a meta.json, else the latest under it or under
    its `ckpt/` (a stage or export folder); None where there is none."""
    if os.path.isdir(os.path.join(path, "ckpt")):
        path = os.path.join(path, "ckpt")
    return path if os.path.exists(os.path.join(path, "meta.json")) else latest(path)


class _Extra(dict):
    """`meta["extra"]`: a key that is not there raises CheckpointError naming it (loaders index it directly)."""

    def __init__(self, items: dict, path: str):
        super().__init__(items)
        self.path = path

    def __missing__(self, key):
        raise CheckpointError(f"checkpoint {self.path}: meta.json has no extra[{key!r}] (fields: {sorted(self)})")


def _check_norm_stats(stats, model_config, where: str) -> None:
    """The normalization stats of `extra`: finite lists, matching lengths (the model's state/action dims; actions
    per dimension or per chunk step), std > 0."""
    if not isinstance(stats, dict):
        raise CheckpointError(f"{where}: extra['norm_stats'] must be a JSON object, got {type(stats).__name__}")
    dims = model_config if isinstance(model_config, dict) else {}
    pairs = [("state", dims.get("state_dim")), ("action", dims.get("action_dim")),
             ("privileged", dims.get("privileged_dim") or None)]
    for name, dim in pairs:
        for part in ("mean", "std"):
            key = f"{name}_{part}"
            if key not in stats:
                if name == "privileged" and not dim:
                    continue
                raise CheckpointError(f"{where}: extra['norm_stats'] has no {key!r}")
            try:
                x = np.asarray(stats[key], np.float64)
            except (TypeError, ValueError) as e:
                raise CheckpointError(f"{where}: extra['norm_stats'][{key!r}] is not a list of numbers ({e})") from e
            d = dim if dim is not None else "D"
            if name == "action" and x.ndim == 2:  # per chunk step (train.normalization): [H, action_dim]
                h = dims.get("chunk")
                if (h is not None and x.shape[0] != h) or (dim is not None and x.shape[1] != dim):
                    raise CheckpointError(f"{where}: extra['norm_stats'][{key!r}] has shape {list(x.shape)}, "
                                          f"expected [{d}] or, per chunk step, [{h if h is not None else 'H'}, {d}]")
            elif x.ndim != 1 or (dim is not None and x.shape[0] != dim):
                raise CheckpointError(f"{where}: extra['norm_stats'][{key!r}] has shape {list(x.shape)}, expected "
                                      f"[{d}]")
            if not np.isfinite(x).all() or (part == "std" and not (x > 0).all()):
                raise CheckpointError(f"{where}: extra['norm_stats'][{key!r}] = {x.tolist()}: expected finite values"
                                      + (" > 0" if part == "std" else ""))


def read_meta(path: str) -> dict:
    """The JSON sidecar of checkpoint `path`, checked (raises CheckpointError naming what is absent or wrong).

    Checks its hash (`meta_sha256`; a checkpoint from before it has none and is read without), the required
    fields and their types, and, when `extra` has them, the normalization stats and the model config's type."""
    try:
        with open(os.path.join(path, "meta.json")) as f:
            meta = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise CheckpointError(f"checkpoint {path}: cannot read meta.json ({e})") from e
    if not isinstance(meta, dict):
        raise CheckpointError(f"checkpoint {path}: meta.json must hold a JSON object, got {type(meta).__name__}")
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path}: format {meta.get('format')!r}, expected {FORMAT}")
    if "meta_sha256" in meta and meta["meta_sha256"] != meta_hash(meta):
        raise CheckpointError(f"checkpoint {path}: meta.json was edited or is corrupt (its content does not hash to "
                              "its meta_sha256)")
    kinds = {"step": (int, "an integer >= 0"), "sha256": (str, "the sha256 hex digest of arrays.npz"),
             "leaves": (dict, "an object {path: [shape, dtype]}"), "extra": (dict, "an object")}
    for key, (kind, allowed) in kinds.items():
        if key not in meta:
            raise CheckpointError(f"checkpoint {path}: meta.json has no {key!r} ({allowed})")
        value = meta[key]
        if not isinstance(value, kind) or isinstance(value, bool) or (key == "step" and value < 0):
            raise CheckpointError(f"checkpoint {path}: meta.json {key!r} = {value!r}: expected {allowed}")
    extra = meta["extra"]
    if "model_config" in extra and not isinstance(extra["model_config"], dict):
        raise CheckpointError(f"checkpoint {path}: extra['model_config'] must be a JSON object, "
                              f"got {type(extra['model_config']).__name__}")
    if "norm_stats" in extra:
        _check_norm_stats(extra["norm_stats"], extra.get("model_config"), f"checkpoint {path}")
    meta["extra"] = _Extra(extra, path)
    return meta


def load_flat(path: str) -> tuple[dict[str, np.ndarray], dict]:
    """(arrays by key path, meta) of checkpoint `path`, after verifying its hash."""
    meta = read_meta(path)
    file = os.path.join(path, "arrays.npz")
    if not os.path.exists(file):
        raise CheckpointError(f"checkpoint {path}: arrays.npz missing")
    if _sha256(file) != meta["sha256"]:
        raise CheckpointError(f"checkpoint {path}: arrays.npz is corrupt (sha256 differs from meta.json)")
    try:
        with np.load(file) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # a truncated zip that still matches its hash cannot happen; be explicit anyway
        raise CheckpointError(f"checkpoint {path}: cannot read arrays.npz ({e})") from e
    bad = _nonfinite_leaves(arrays)
    if bad:
        raise CheckpointError(f"checkpoint {path}: non-finite values in {len(bad)} leaves "
                              f"({', '.join(bad[:8])}{' ...' if len(bad) > 8 else ''})")
    return arrays, meta


def restore(path: str, template, prefix: str = "") -> tuple[Any, dict]:
    """(pytree shaped like `template` filled from checkpoint `path`, meta); checks keys/shapes/dtypes.

    With `prefix` (e.g. "params"), only the leaves under it are read (the template is that subtree).
    """
    arrays, meta = load_flat(path)
    if prefix:
        head = prefix.rstrip("/") + "/"
        arrays = {k[len(head):]: v for k, v in arrays.items() if k.startswith(head)}
    want = flatten(template)
    missing = sorted(set(want) - set(arrays))
    unexpected = sorted(set(arrays) - set(want))
    wrong = [
        f"{k}: checkpoint {list(arrays[k].shape)} {arrays[k].dtype}, expected {list(np.shape(v))} {np.dtype(v.dtype)}"
        for k, v in want.items()
        if k in arrays and (tuple(arrays[k].shape) != tuple(np.shape(v)) or arrays[k].dtype != v.dtype)
    ]
    if missing or unexpected or wrong:
        lines = [f"checkpoint {path} does not match the model/optimizer being restored:"]
        for title, items in (("missing", missing), ("unexpected", unexpected), ("shape/dtype", wrong)):
            if items:
                lines.append(f"  {title} ({len(items)}): " + "; ".join(items[:8]) + (" ..." if len(items) > 8 else ""))
        raise CheckpointError("\n".join(lines))
    leaves = [arrays[k] for k in want]
    return jax.tree.unflatten(jax.tree.structure(template), leaves), meta


def check_extra(meta: dict, key: str, expected, path: str = "", got=None) -> None:
    """Raise CheckpointError unless meta["extra"][key] (or `got`) == expected (e.g. the model config)."""
    got = meta.get("extra", {}).get(key) if got is None else got
    if got != expected:
        diff = expected
        if isinstance(got, dict) and isinstance(expected, dict):
            diff = {k: (got.get(k), expected.get(k)) for k in set(got) | set(expected) if got.get(k) != expected.get(k)}
        raise CheckpointError(f"checkpoint {path}: '{key}' differs from the one requested: {diff} (checkpoint, requested)")
