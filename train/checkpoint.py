"""Checkpoints: a pytree saved as `.npz` of flattened key paths plus a JSON sidecar.

Layout of one checkpoint folder `DIR/step_000123/`:
- `arrays.npz`: one entry per leaf, named by its key path (`params/slow/blocks/0/attn/qkv`).
- `meta.json`: `{"format": 1, "step": ..., "sha256": <of arrays.npz>, "leaves": {path: [shape, dtype]},
  "extra": {...}}` where `extra` holds the configs, tokenizer and normalization stats (plain JSON).
Writes go to a temporary folder renamed into place, so a crash never leaves a half checkpoint under
the final name. Restoring checks the hash, the key set, and every shape and dtype against a template
pytree, and raises `CheckpointError` naming what differs.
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


def save(directory: str, step: int, tree, extra: dict | None = None) -> str:
    """Write `tree` (device or host arrays) as checkpoint `directory/step_<step>`; returns its path."""
    final = os.path.join(directory, f"step_{step:07d}")
    tmp = final + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    arrays = {k: np.asarray(v) for k, v in flatten(jax.device_get(tree)).items()}
    np.savez(os.path.join(tmp, "arrays.npz"), **arrays)
    meta = {
        "format": FORMAT,
        "step": int(step),
        "sha256": _sha256(os.path.join(tmp, "arrays.npz")),
        "leaves": {k: [list(v.shape), str(v.dtype)] for k, v in arrays.items()},
        "extra": extra or {},
    }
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


def read_meta(path: str) -> dict:
    """The JSON sidecar of checkpoint `path` (raises CheckpointError if absent or unreadable)."""
    try:
        with open(os.path.join(path, "meta.json")) as f:
            meta = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise CheckpointError(f"checkpoint {path}: cannot read meta.json ({e})") from e
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path}: format {meta.get('format')!r}, expected {FORMAT}")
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
