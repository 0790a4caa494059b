"""Demo dataset over the shards of `envs_mjx.generate`, with the dual-stream offset sampling.

A sample takes the slow inputs (images, instruction) at frame t and the fast inputs (state, touch),
the contact label and the target action chunk at frame t + k: k uniform in [0, h), h uniform in
(1, H) per sample when the variant trains dual-stream (the paper's random h:1 ratio, Sec. 3.3),
k = 0 otherwise. Chunk steps past the episode end repeat the last action and get action_mask 0.

Host batches keep images and vt_image as uint8 (4x less to copy); `to_model_batch` turns them into
the float32 layout of docs/interfaces.md on device, inside the jitted step.
"""
from __future__ import annotations

import json
import os
import queue
import sys
import threading
from typing import Iterator

import jax
import jax.numpy as jnp
import numpy as np

from train.action_space import to_relative
from train.normalization import NormStats, action_stats, compute_stats, normalize
from train.policy import TACTILE_FORMATS

UINT8_FIELDS = ("images", "vt_image")
INSPECTION_FIELDS = ("offset", "ratio", "episode", "frame")


def sample_offsets(rng: np.random.Generator, n: int, chunk: int, dual_stream: bool):
    """(h [n], k [n]) int32: h uniform in {2..H-1} and k uniform in {0..h-1}; h = 1, k = 0 if not dual."""
    if not dual_stream or chunk < 3:  # (1, H) holds no integer for H <= 2
        return np.ones(n, np.int32), np.zeros(n, np.int32)
    h = rng.integers(2, chunk, size=n)
    k = np.minimum((rng.random(n) * h).astype(np.int64), h - 1)
    return h.astype(np.int32), k.astype(np.int32)


def chunk_indices(fast_t: np.ndarray, length: np.ndarray, chunk: int):
    """Frame indices [n, H] of the chunk starting at `fast_t`, clipped to the episode, and its mask."""
    idx = fast_t[:, None] + np.arange(chunk)[None, :]
    mask = idx < length[:, None]
    return np.minimum(idx, length[:, None] - 1), mask.astype(np.float32)


def successful_only(dataset: "DemoDataset") -> tuple[dict, np.ndarray]:
    """A `DemoDataset(extra_fields=("stage",), select=successful_only)`: only the episodes whose oracle reached every
    sub-stage of its task (the most of `stage`, the sub-stages done `[N, T]`, over the valid frames equal to the
    task's count in the manifest's `stage_names`). Clean demos of the six tasks succeed ~100% and lose nothing; DART
    demos (`envs_mjx/dart.py`) fail part of their contact phases (unzip_bag at 1.5 cm: half), which a policy would
    otherwise imitate. Raises if a task keeps no episode."""
    m = dataset.manifest
    ids = m.get("task_ids") or {t: i for i, t in enumerate(m["tasks"])}  # synthetic shards number tasks in order
    names = {int(ids[t]): t for t in dataset.tasks}
    tid = dataset.data["task_id"]
    needed = np.array([len(m["stage_names"][names[int(i)]]) for i in tid])
    valid = np.arange(dataset.data["stage"].shape[1])[None, :] < dataset.length[:, None]
    ok = np.where(valid, dataset.data["stage"], 0).max(1) >= needed
    for i, task in names.items():
        if not ok[tid == i].any():
            raise ValueError(f"{dataset.root}: no {task} episode reached all its sub-stages; nothing to keep")
    return {k: v[ok] for k, v in dataset.data.items()}, dataset.length[ok]


def dart_until_grasp(dataset: "DemoDataset") -> tuple[dict, np.ndarray]:
    """A `DemoDataset(extra_fields=("stage", "noisy"), select=dart_until_grasp)`: every DART episode (a shard whose
    folder recorded `action_noise`, envs_mjx/dart.py) cut to its frames before its first sub-stage is done (the reach:
    the offsets' corrections, also low beside the object), every clean episode whole (the grasp and the contact phase
    as the oracle does them). A DART grasp is made from a displaced pose, and a policy trained on what follows it
    does the contact phases worse (docs/results.md); its reach frames alone teach the way back. A DART episode
    whose first sub-stage is done within 2 frames is dropped."""
    noisy = dataset.data["noisy"]
    if not noisy.any():
        raise ValueError(f"{dataset.root}: no DART episode (no shard records action_noise): nothing to cut")
    valid = np.arange(dataset.data["stage"].shape[1])[None, :] < dataset.length[:, None]
    done = valid & (dataset.data["stage"] >= 1)
    first = np.where(done.any(1), done.argmax(1), dataset.length)  # frames of the reach (<= the valid ones)
    length = np.where(noisy, first, dataset.length).astype(np.int32)
    keep = length >= 2
    return {k: v[keep] for k, v in dataset.data.items()}, length[keep]


class DemoDataset:
    """The episodes of the selected tasks, held in host memory (only the fields the model reads)."""

    def __init__(self, root: str, tasks=None, tactile_format: str | None = "force6d", relative_chunk: int = 0,
                 privileged: bool = False, episodes: int | None = None,
                 extra_fields: tuple[str, ...] = (), select=None, per_step_stats: bool = False):
        """`relative_chunk` H > 0: `self.stats` for relative actions (`train.action_space`), over every valid
        frame's H-step chunk (`per_step_stats`: one mean and std per chunk step and dimension, `[H, 14]`, else per
        dimension); 0: absolute actions. `privileged`: also read obs["privileged"] (the simulator's
        object pose, a diagnostic model input; demos written before it existed lack it). `episodes`: keep only the
        first N episodes of each task (N = None: all), e.g. 16 for the "memorize" rung. `extra_fields`: more shard
        fields to hold (e.g. "stage"); `select(dataset)` -> (data, length): a cut of the episodes made before the
        stats (e.g. the contact phase of `train.contact_phase`)."""
        with open(os.path.join(root, "manifest.json")) as f:
            self.manifest = json.load(f)
        self.root = root
        all_tasks = list(self.manifest["tasks"])
        self.tasks = list(tasks) if tasks else all_tasks
        unknown = set(self.tasks) - set(all_tasks)
        if unknown:
            raise ValueError(f"tasks {sorted(unknown)} not in dataset {root} (has {all_tasks})")
        if tactile_format is not None and tactile_format not in TACTILE_FORMATS:
            raise ValueError(f"unknown tactile format {tactile_format!r}; choose from {TACTILE_FORMATS}")
        self.tactile_format = tactile_format
        fields = ["state", "action", "contact", "instruction", "task_id", "images"]
        fields += [tactile_format] if tactile_format else []
        fields += ["privileged"] if privileged else []
        fields += [f for f in extra_fields if f not in fields]
        if privileged and "privileged" not in self.manifest.get("fields", {}):
            raise ValueError(f"{root} has no 'privileged' field (demos generated before it existed): generate them again")
        parts = {k: [] for k in fields}
        lengths = []
        for shard in self.manifest["shards"]:
            if shard["task"] not in self.tasks:
                continue
            with np.load(os.path.join(root, shard["file"])) as z:
                n, horizon = z["action"].shape[:2]
                for k in fields:
                    if k == "noisy":  # per episode: its folder rolled it out with DART offsets (`merge` keeps it)
                        parts[k].append(np.full(n, bool(shard.get("action_noise", self.manifest.get("action_noise")))))
                    else:
                        parts[k].append(z[k])
                lengths.append(z["length"] if "length" in z.files else np.full(n, horizon, np.int32))
        if not lengths:
            raise ValueError(f"no shards for tasks {self.tasks} in {root}")
        self.data = {k: np.concatenate(v) for k, v in parts.items()}
        self.length = np.concatenate(lengths).astype(np.int32)  # [N] valid frames per episode
        self.dropped = self._drop_nonfinite()
        self.num_read = len(self.length)  # episodes read (finite), before `select` and `episodes`
        if select is not None:
            self.data, self.length = select(self)
        if episodes is not None:
            if episodes < 1:
                raise ValueError(f"episodes={episodes}: expected >= 1 per task (or None for all)")
            tid = self.data["task_id"]
            keep = np.concatenate([np.flatnonzero(tid == t)[:episodes] for t in np.unique(tid)])
            self.data = {k: v[keep] for k, v in self.data.items()}
            self.length = self.length[keep]
        self.num_episodes, self.horizon = self.data["action"].shape[:2]
        valid = np.arange(self.horizon)[None, :] < self.length[:, None]
        actions = self._relative_chunks(relative_chunk) if relative_chunk else self.data["action"][valid]
        self.stats = compute_stats(self.data["state"][valid], actions, relative_actions=bool(relative_chunk),
                                   privileged=self.data["privileged"][valid] if privileged else None,
                                   per_step=per_step_stats)
        # task-balanced sampling: pick a task uniformly, then one of its episodes
        tid = self.data["task_id"]
        self._episodes_by_task = [np.flatnonzero(tid == t) for t in np.unique(tid)]

    def _drop_nonfinite(self) -> list[int]:
        """Drop (and name, on stderr) every episode with a NaN or inf in a float field it reads, within its
        valid frames: a physics blow-up must not reach the stats or a batch. Returns the dropped indices
        (positions in the shards' order, before `episodes=` selection)."""
        valid = np.arange(self.data["action"].shape[1])[None, :] < self.length[:, None]
        ok = np.ones(len(self.length), bool)
        for k, v in self.data.items():
            if np.issubdtype(v.dtype, np.floating) and v.ndim >= 2:
                frame_ok = np.isfinite(v).reshape(v.shape[0], v.shape[1], -1).all(-1)
                ok &= (frame_ok | ~valid).all(1)
        dropped = np.flatnonzero(~ok).tolist()
        if dropped:
            if not ok.any():
                raise ValueError(f"{self.root}: every episode has non-finite frames; the demos are unusable")
            print(f"DemoDataset: dropping {len(dropped)} of {len(ok)} episodes with non-finite frames "
                  f"(indices {dropped[:20]}{' ...' if len(dropped) > 20 else ''})", file=sys.stderr, flush=True)
            self.data = {k: v[ok] for k, v in self.data.items()}
            self.length = self.length[ok]
        return dropped

    def _relative_chunks(self, chunk: int) -> np.ndarray:
        """Every valid frame's chunk relative to its state `[frames, H, 14]` (chunk steps past the end repeat
        the last action, as in `sample`)."""
        out = []
        for ep, n in enumerate(self.length):
            t = np.arange(n)
            idx, _ = chunk_indices(t, np.full(n, n), chunk)
            out.append(to_relative(self.data["action"][ep][idx], self.data["state"][ep][t]))
        return np.concatenate(out)

    def sample(self, rng: np.random.Generator, batch_size: int, chunk: int, dual_stream: bool,
               stats: NormStats | None = None) -> dict:
        """A host batch (numpy) in the training layout of docs/interfaces.md (images still uint8)."""
        stats = self.stats if stats is None else stats
        task = rng.integers(len(self._episodes_by_task), size=batch_size)
        ep = np.array([rng.choice(self._episodes_by_task[t]) for t in task])
        h, k = sample_offsets(rng, batch_size, chunk, dual_stream)
        length = self.length[ep]
        k = np.minimum(k, length - 1)
        t = (rng.random(batch_size) * (length - k)).astype(np.int64)  # slow frame; t + k < length
        fast_t = t + k
        idx, mask = chunk_indices(fast_t, length, chunk)
        d = self.data
        slow = {"instruction": d["instruction"][ep].astype(np.int32)}
        if "images" in d:
            slow["images"] = d["images"][ep, t]
        fast = {"state": normalize(d["state"][ep, fast_t], stats.state_mean, stats.state_std).astype(np.float32)}
        extra = {}
        if "privileged" in d:
            norm = lambda x: normalize(x, stats.privileged_mean, stats.privileged_std).astype(np.float32)  # noqa: E731
            fast["privileged"] = norm(d["privileged"][ep, fast_t])  # a model input (cfg.privileged_dim)
            extra["aux_privileged"] = norm(d["privileged"][ep, t])  # the probe's target, at the slow frame
        if self.tactile_format:
            fast["tactile"] = {self.tactile_format: d[self.tactile_format][ep, fast_t]}
        actions = d["action"][ep[:, None], idx]
        if stats.relative_actions:
            actions = to_relative(actions, d["state"][ep, fast_t])
        actions = normalize(actions, *action_stats(stats, chunk))
        return {
            "slow": slow,
            "fast": fast,
            "actions": actions.astype(np.float32),
            "action_mask": mask,
            "contact": d["contact"][ep, fast_t].astype(np.float32),
            **extra,
            # inspection fields (dropped by to_model_batch): k, h, episode index, fast frame t + k
            "offset": k.astype(np.int32), "ratio": h.astype(np.int32),
            "episode": ep.astype(np.int32), "frame": fast_t.astype(np.int32),
        }


def to_model_batch(batch: dict) -> dict:
    """uint8 image fields -> float32 in [0, 1]; drops the inspection fields. Runs on device."""
    def convert(path, x):
        name = jax.tree_util.keystr(path[-1:], simple=True)
        return x.astype(jnp.float32) / 255.0 if name in UINT8_FIELDS and x.dtype == jnp.uint8 else x
    out = {k: v for k, v in batch.items() if k not in INSPECTION_FIELDS}
    return jax.tree_util.tree_map_with_path(convert, out)


def prefetch(make_batch, steps, put, size: int = 2) -> Iterator:
    """Yield `put(make_batch(step))` for each step of `steps`, built by a daemon thread `size` ahead."""
    q: queue.Queue = queue.Queue(maxsize=size)
    stop = threading.Event()

    def worker():
        for step in steps:
            try:
                item = put(make_batch(step))
            except BaseException as e:  # hand the error to the consumer instead of hanging it
                item = e
            while not stop.is_set():
                try:
                    q.put(item, timeout=0.1)
                    break
                except queue.Full:
                    continue
            if stop.is_set():
                return

    thread = threading.Thread(target=worker, daemon=True)
    thread.start()
    try:
        for _ in steps:
            item = q.get()
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:  # on exhaustion, error or close(): let the worker finish its batch and exit before we return
        stop.set()
        thread.join(timeout=30)
