"""A tiny synthetic demo set in the shard format of docs/interfaces.md (tests and the scaling benchmark).

Smooth random trajectories with state = action one frame late, contact on the second half of each
episode and force on the pads while in contact, so losses have something to learn. Not a task.
"""
from __future__ import annotations

import json
import os

import numpy as np


def write_synthetic_shards(root: str, *, tasks=("stamp", "pick_place"), episodes: int = 4, horizon: int = 24,
                           image_size: int = 32, vt_size: int = 16, n_stages: int = 2, seed: int = 0,
                           lengths=None) -> str:
    """Write `root/manifest.json` and one shard per task; `lengths` [episodes] makes episodes end early."""
    os.makedirs(root, exist_ok=True)
    rng = np.random.default_rng(seed)
    n, T = episodes, horizon
    length = np.full(n, T, np.int32) if lengths is None else np.asarray(lengths, np.int32)
    shards = []
    for task_id, task in enumerate(tasks):
        walk = np.cumsum(rng.normal(0, 0.01, (n, T, 14)), axis=1).astype(np.float32)
        action = walk + rng.normal(0, 0.1, (n, 1, 14)).astype(np.float32)
        state = np.concatenate([action[:, :1], action[:, :-1]], axis=1)
        contact = (np.arange(T)[None, :] >= length[:, None] // 2).astype(np.float32) * np.ones((n, 1), np.float32)
        force6d = rng.normal(0, 0.1, (n, T, 4, 6)).astype(np.float32) + 3.0 * contact[..., None, None]
        stage = np.minimum((np.arange(T)[None, :] * n_stages) // T, n_stages).astype(np.int32) * np.ones((n, 1), np.int32)
        arrays = {
            "images": rng.integers(0, 256, (n, T, 3, image_size, image_size, 3), dtype=np.uint8),
            "state": state, "action": action, "force6d": force6d,
            "marker2d": rng.normal(0, 0.05, (n, T, 4, 63, 2)).astype(np.float32),
            "vt_image": rng.integers(0, 256, (n, T, 4, vt_size, vt_size, 3), dtype=np.uint8),
            "contact": contact, "stage": stage,
            "privileged": action[..., :8].copy(),  # stands in for the target pose (envs_mjx PRIVILEGED_DIM = 8)
            "success": stage[..., None] > np.arange(n_stages)[None, None, :],
            "instruction": rng.integers(1, 100, (n, 16)).astype(np.int32),
            "task_id": np.full(n, task_id, np.int32),
            "length": length,
        }
        file = f"{task}_0.npz"
        np.savez(os.path.join(root, file), **arrays)
        shards.append({"file": file, "task": task, "episodes": n})
    manifest = {
        "tasks": list(tasks), "episodes": n * len(tasks), "seed": seed, "horizon": T, "control_dt": 0.04,
        "fields": {k: {"shape": list(v.shape[1:]), "dtype": str(v.dtype)} for k, v in arrays.items()},
        "tokenizer": {"kind": "synthetic"}, "shards": shards,
        "stage_names": {t: [f"stage{i}" for i in range(n_stages)] for t in tasks},
    }
    with open(os.path.join(root, "manifest.json"), "w") as f:
        json.dump(manifest, f, indent=1)
    return root
