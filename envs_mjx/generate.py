"""Scripted demonstrations to disk: vmap x scan rollouts, chunked, sharded, with a manifest.

    python -m envs_mjx.generate --task NAME|all --episodes N --seed S --out DIR [--chunk 32]

Layout (docs/interfaces.md): DIR/manifest.json and DIR/<task>_<k>.npz, one shard per chunk, each
array with a leading [n_episodes, T] (or [n_episodes]). Deterministic for a seed: episode i of a
task always gets the key fold_in(fold_in(PRNGKey(seed), task_id), i), whatever the chunking.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

FRAME_FIELDS = ("images", "state", "action", "force6d", "marker2d", "vt_image", "contact", "privileged", "stage",
                "success")


def _shard_arrays(states, frames, task_id: int) -> dict:
  out = {k: np.asarray(frames[k]) for k in FRAME_FIELDS}
  out["stage"] = out["stage"].astype(np.int32)
  out["success"] = out["success"].astype(bool)
  out["instruction"] = np.asarray(states.obs["instruction"]).astype(np.int32)
  out["task_id"] = np.full((out["state"].shape[0],), task_id, np.int32)
  return out


def nonfinite_episodes(arrays: dict) -> list[int]:
  """Indices of the episodes of a shard with a NaN or inf in any float frame field."""
  n = arrays["task_id"].shape[0]
  ok = np.ones(n, bool)
  for k in FRAME_FIELDS:
    a = arrays[k]
    if np.issubdtype(a.dtype, np.floating):
      ok &= np.isfinite(a.reshape(n, -1)).all(1)
  return np.flatnonzero(~ok).tolist()


def generate(tasks, episodes: int, seed: int, out: str, chunk: int = 32, image_size: int = 32,
             horizon: int | None = None, progress: bool = True, noise=None) -> dict:
  """Write shards + manifest for `tasks`; returns the manifest. `noise`: an `envs_mjx.dart.ActionNoise` (DART demos:
  the oracle's command plus that noise executed, the clean command recorded) or None (clean demos)."""
  import envs_mjx
  from envs_mjx import rollout
  import envs_mjx.tasks as tasks_lib
  from tqdm import tqdm

  os.makedirs(out, exist_ok=True)
  specs = [tasks_lib.get(t) for t in tasks]
  horizon = horizon or max(s.horizon for s in specs)
  manifest = {"tasks": list(tasks), "episodes": episodes, "seed": seed, "horizon": horizon,
              "control_dt": envs_mjx.CONTROL_DT, "image_size": image_size, "fields": {}, "tokenizer": None,
              "shards": [], "stage_names": {}, "task_ids": {}, "instructions": {}, "physics": {},
              "action_noise": None if noise is None else noise.check()._asdict()}
  bar = tqdm(total=episodes * len(tasks), unit="ep", disable=not progress)
  for name in tasks:
    env = envs_mjx.make(name, image_size=image_size, horizon=horizon)
    tid = tasks_lib.task_id(name)
    manifest["stage_names"][name] = list(env.stage_names)
    manifest["task_ids"][name] = tid
    manifest["physics"][name] = int(env.spec.physics)  # the task's physics revision the demos were rolled out in
    manifest["instructions"][name] = list(env.spec.sentences)
    manifest["tokenizer"] = env.tokenizer.to_dict()

    def write(start, states, frames, name=name, tid=tid):
      arrays = _shard_arrays(states, frames, tid)
      k = start // chunk
      fname = f"{name}_{k}.npz"
      np.savez(os.path.join(out, fname), **arrays)
      bad = nonfinite_episodes(arrays)
      if bad:  # a physics blow-up: kept on disk for inspection, named here, dropped by train.dataset
        print(f"generate: {name} shard {k}: episodes {[start + i for i in bad]} have non-finite frames",
              file=sys.stderr, flush=True)
      manifest["shards"].append({"file": fname, "task": name, "episodes": int(arrays["task_id"].shape[0]),
                                 "nonfinite_episodes": [start + i for i in bad]})
      for f, a in arrays.items():
        lead = 1 if f in ("instruction", "task_id") else 2
        manifest["fields"][f] = {"shape": list(a.shape[lead:]), "dtype": str(a.dtype)}
      bar.update(arrays["task_id"].shape[0])
      bar.set_postfix(task=name)

    rollout.run_chunked(env, seed, episodes, min(chunk, episodes), recorded=True, on_chunk=write, salt=tid,
                        noise=noise)
  bar.close()
  with open(os.path.join(out, "manifest.json"), "w") as f:
    json.dump(manifest, f, indent=1)
  return manifest


def main(argv=None) -> int:
  import envs_mjx
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--task", required=True, help=f"'all' or one of: {', '.join(envs_mjx.tasks())}")
  p.add_argument("--episodes", type=int, default=64, help="per task")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--out", required=True)
  p.add_argument("--chunk", type=int, default=32, help="envs per batch (bounds memory)")
  p.add_argument("--image-size", type=int, default=32)
  p.add_argument("--horizon", type=int, default=None, help="control steps (default: the longest task's)")
  p.add_argument("--action-noise", type=float, default=0.0, metavar="SIGMA",
                 help="DART demos (envs_mjx/dart.py): std in metres of a smooth random offset on each arm's executed "
                      "position (the clean command is recorded); 0 = clean demos")
  p.add_argument("--action-noise-rho", type=float, default=0.9, metavar="RHO",
                 help="per-step correlation of that offset, in [0, 1)")
  p.add_argument("--action-noise-near", type=float, default=0.0, metavar="M",
                 help="reach-only DART: the offset also fades with each arm's distance to its target, gone within M "
                      "metres (whole beyond 2 M), so grasps are the oracle's own (envs_mjx/dart.py; default 0: off)")
  a = p.parse_args(argv)
  tasks = list(envs_mjx.tasks()) if a.task == "all" else [a.task]
  for t in tasks:
    if t not in envs_mjx.tasks():
      p.error(f"unknown task {t!r}; valid tasks: {', '.join(envs_mjx.tasks())}")
  noise = None
  if a.action_noise:
    from envs_mjx.dart import ActionNoise
    try:
      noise = ActionNoise(a.action_noise, a.action_noise_rho, a.action_noise_near).check()
    except ValueError as e:
      p.error(str(e))
  m = generate(tasks, a.episodes, a.seed, a.out, a.chunk, a.image_size, a.horizon, noise=noise)
  print(f"wrote {len(m['shards'])} shards for {', '.join(tasks)} to {a.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
