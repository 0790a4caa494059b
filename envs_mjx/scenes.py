"""Rendered scenes without demonstrations: the cameras, instruction and target pose of freshly reset episodes.

A scripted demo costs a whole episode of physics; a scene is one reset and one render, ~100x cheaper, so
tens of thousands of layouts fit where a few hundred demos do. They are the grounding data of the slow
stream (the VLM stand-in): which object the instruction names and where it is, and where it goes
(`obs["privileged"]`). Scene i of a task uses the key fold_in(fold_in(PRNGKey(seed), task_id), i), as
`envs_mjx.generate` does for demo i, so pick a seed the demos and evals do not use.

`--along trajectory` takes each scene at a random control step of the scripted episode from that reset instead
(uniform in [0, horizon)): arms moved, objects carried, as in the demos' own frames, at the cost of a whole episode
of physics per scene (a demo's cost, but one frame kept).

`--along approach` takes the reset scene with each reaching gripper placed near its target, as on the way down
(`approach_pose`: APPROACH_XY m either way in x and y, APPROACH_Z above it, the one-arm tasks' grasp yaw; no
physics, one render): the views a wrist camera has in the last centimetres of a reach, which reset scenes never
show and which are 9% of a demo's frames, and where the shipped checkpoint's probe reads the object worst
(docs/results.md). One-arm tasks move the right gripper, bimanual ones both. `--along mixed`: even scenes at reset,
odd ones of the approach (one folder, one file per task: the grounding data of both kinds).

    python -m envs_mjx.scenes --task NAME|all --scenes N --seed S --out DIR [--chunk 256] [--image-size 32]
                              [--along reset|trajectory|approach|mixed] [--horizon 200]

Writes DIR/<task>.npz: images uint8 [N, 3, H, W, 3], instruction int32 [N, 16], privileged float32 [N, 8],
state float32 [N, 14]; DIR/manifest.json names the tasks, counts, seed and image size.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

FIELDS = ("images", "instruction", "privileged", "state")


ALONG = ("reset", "trajectory", "approach", "mixed")
APPROACH_XY = 0.04  # m: the placed gripper's horizontal offset from its target, uniform in [-0.04, 0.04] per axis
APPROACH_Z = (0.02, 0.12)  # m: its height above the target, uniform
APPROACH_YAW = 0.3  # rad: its yaw's spread about the grasp yaw (one-arm tasks) or the home yaw (bimanual)


def scene_key(seed: int, task: str, i):
  """The reset key of scene i (an int or a traced int32) of `task`: fold_in(fold_in(PRNGKey(seed), task id), i)."""
  import jax

  import envs_mjx.tasks as tasks_lib
  return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), tasks_lib.task_id(task)), i)


def approach_pose(home, privileged, two_arms: bool, key):
  """Pose joints `[2, 6]` of grippers near their targets: `home [2, 6]` (the reset pose) with each reaching arm's
  x, y, z set to its target (`privileged`: envs_mjx.task's one-arm or two-arm layout) plus a random offset, and its
  yaw to the grasp yaw (one-arm) or home (bimanual) plus a little noise. One-arm tasks reach with the right arm."""
  import jax
  import jax.numpy as jnp

  kxy, kz, kyaw = jax.random.split(key, 3)
  if two_arms:
    targets, move = jnp.stack([privileged[0:3], privileged[3:6]]), jnp.array([True, True])
    yaw = home[:, 5]
  else:
    targets, move = jnp.stack([home[0, :3], privileged[0:3]]), jnp.array([False, True])
    yaw = home[:, 5].at[1].set(jnp.arctan2(privileged[4], privileged[3]))
  offset = jnp.concatenate([jax.random.uniform(kxy, (2, 2), minval=-APPROACH_XY, maxval=APPROACH_XY),
                            jax.random.uniform(kz, (2, 1), minval=APPROACH_Z[0], maxval=APPROACH_Z[1])], -1)
  yaw = yaw + jax.random.uniform(kyaw, (2,), minval=-APPROACH_YAW, maxval=APPROACH_YAW)
  placed = home.at[:, :3].set(targets + offset).at[:, 5].set(yaw)
  return jnp.where(move[:, None], placed, home)


def render_scenes(task: str, n: int, seed: int, image_size: int = 32, chunk: int = 256,
                  progress: bool = True, along: str = "reset", horizon: int = 200) -> dict:
  """The observations of `n` episodes of `task` (numpy, images as uint8), `chunk` envs at a time: at reset,
  (`along="trajectory"`) at a random step in [0, horizon) of the scripted episode from that reset, or
  (`along="approach"`) at reset with the reaching grippers placed near their targets (`approach_pose`), or
  (`along="mixed"`) at reset for even i and of the approach for odd i."""
  import jax
  import jax.numpy as jnp
  from tqdm import tqdm

  import envs_mjx
  from envs_mjx.rollout import episode, to_uint8

  if n < 1 or chunk < 1 or horizon < 1:
    raise ValueError(f"render_scenes: n={n}, chunk={chunk} and horizon={horizon} must be >= 1")
  if along not in ALONG:
    raise ValueError(f"render_scenes: along={along!r}: expected one of {ALONG}")
  env = envs_mjx.make(task, image_size=image_size)

  def fields(obs):
    return {**{k: obs[k] for k in FIELDS if k != "images"}, "images": to_uint8(obs["images"])}

  def scene(i):
    key = scene_key(seed, task, i)
    if along == "reset":
      return fields(env.reset(key).obs)
    if along in ("approach", "mixed"):
      state = env.reset(key)
      home = state.obs["state"].reshape(2, 7)[:, :6]
      pose = approach_pose(home, state.obs["privileged"], env.spec.two_arms, jax.random.fold_in(key, 2))
      placed = fields(env.posed_observation(state, pose, jax.random.fold_in(key, 3)))
      if along == "approach":
        return placed
      return jax.tree.map(lambda a, r: jnp.where(i % 2 == 1, a, r), placed, fields(state.obs))  # odd: approach
    # the reset key is demo i's; the time comes from a key of its own, so the layout matches the reset scene
    t = jax.random.randint(jax.random.fold_in(key, 1), (), 0, horizon)
    _, frames = episode(env, key, record=lambda state, action: fields(state.obs), horizon=horizon)  # [T, ...]
    return jax.tree.map(lambda x: x[t], frames)

  reset = jax.jit(jax.vmap(scene))

  parts = {k: [] for k in FIELDS}
  for start in tqdm(range(0, n, chunk), desc=f"scenes {task}", unit="chunk", disable=not progress):
    ids = np.arange(start, start + chunk, dtype=np.int32)  # a full chunk (one compile); the tail is cut below
    out = jax.device_get(reset(ids))
    for k in FIELDS:
      parts[k].append(np.asarray(out[k])[: n - start])
  return {k: np.concatenate(v) for k, v in parts.items()}


def write_scenes(tasks, n: int, seed: int, out: str, image_size: int = 32, chunk: int = 256,
                 progress: bool = True, along: str = "reset", horizon: int = 200) -> dict:
  os.makedirs(out, exist_ok=True)
  manifest = {"tasks": list(tasks), "scenes": n, "seed": seed, "image_size": image_size, "along": along,
              "files": {}}
  if along == "trajectory":
    manifest["horizon"] = horizon
  for task in tasks:
    arrays = render_scenes(task, n, seed, image_size, chunk, progress, along, horizon)
    bad = ~np.isfinite(arrays["privileged"]).all(1) | ~np.isfinite(arrays["state"]).all(1)
    if bad.any():
      raise ValueError(f"{task}: scenes {np.flatnonzero(bad)[:10].tolist()} have non-finite reset values")
    np.savez(os.path.join(out, f"{task}.npz"), **arrays)
    manifest["files"][task] = f"{task}.npz"
  with open(os.path.join(out, "manifest.json"), "w") as f:
    json.dump(manifest, f, indent=1)
  return manifest


def merge_scenes(roots, out: str) -> dict:
  """One scenes folder `out` whose manifest points at the task files of every folder of `roots` (e.g. one task
  each, rendered by parallel processes); the files stay where they are. Same image size required."""
  manifests = []
  for r in roots:
    with open(os.path.join(r, "manifest.json")) as f:
      manifests.append(json.load(f))
  sizes = {m["image_size"] for m in manifests}
  if len(sizes) > 1:
    raise ValueError(f"scenes {list(roots)} differ in image size: {sorted(sizes)}")
  os.makedirs(out, exist_ok=True)
  merged = {"tasks": [], "scenes": min(m["scenes"] for m in manifests), "seed": [m["seed"] for m in manifests],
            "image_size": sizes.pop(), "files": {}, "merged_from": [os.path.abspath(r) for r in roots]}
  for r, m in zip(roots, manifests):
    for t in m["tasks"]:
      if t in merged["files"]:
        raise ValueError(f"task {t} appears in more than one of {list(roots)}")
      merged["tasks"].append(t)
      merged["files"][t] = os.path.relpath(os.path.join(r, m["files"][t]), out)
  with open(os.path.join(out, "manifest.json"), "w") as f:
    json.dump(merged, f, indent=1)
  return merged


def is_scenes(root: str) -> bool:
  """Whether `root` is a scenes folder (not a demo folder)."""
  with open(os.path.join(root, "manifest.json")) as f:
    return "scenes" in json.load(f)


def load_scenes(root: str, tasks=None) -> dict:
  """The arrays of `root` for `tasks` (default: all), concatenated, plus `task` names per scene."""
  with open(os.path.join(root, "manifest.json")) as f:
    manifest = json.load(f)
  tasks = list(tasks) if tasks else manifest["tasks"]
  missing = sorted(set(tasks) - set(manifest["tasks"]))
  if missing:
    raise ValueError(f"scenes {root} lack tasks {missing} (has {manifest['tasks']})")
  parts = {k: [] for k in FIELDS}
  for t in tasks:
    with np.load(os.path.join(root, manifest["files"][t])) as z:
      for k in FIELDS:
        parts[k].append(z[k])
  return {k: np.concatenate(v) for k, v in parts.items()}


def main(argv=None) -> int:
  import envs_mjx
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--task", required=True, help=f"'all' or one of: {', '.join(envs_mjx.tasks())}")
  p.add_argument("--scenes", type=int, default=4096, help="per task")
  p.add_argument("--seed", type=int, default=1000)
  p.add_argument("--out", required=True)
  p.add_argument("--chunk", type=int, default=256)
  p.add_argument("--image-size", type=int, default=32)
  p.add_argument("--along", choices=ALONG, default="reset",
                 help="reset: the first frame; trajectory: a random step of the scripted episode; approach: the "
                      "reset scene with the reaching grippers placed near their targets; mixed: even scenes reset, odd approach")
  p.add_argument("--horizon", type=int, default=200, help="--along trajectory: steps the scene time is drawn from")
  a = p.parse_args(argv)
  tasks = envs_mjx.tasks() if a.task == "all" else [a.task]
  if a.task != "all" and a.task not in envs_mjx.tasks():
    p.error(f"--task {a.task!r}: choose 'all' or one of {', '.join(envs_mjx.tasks())}")
  for name, v in (("--scenes", a.scenes), ("--chunk", a.chunk), ("--image-size", a.image_size),
                  ("--horizon", a.horizon)):
    if v < 1:
      p.error(f"{name} {v}: expected >= 1")
  write_scenes(tasks, a.scenes, a.seed, a.out, a.image_size, min(a.chunk, a.scenes), along=a.along,
               horizon=a.horizon)
  print(f"wrote {a.scenes} scenes per task ({a.along}) of {', '.join(tasks)} to {a.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
