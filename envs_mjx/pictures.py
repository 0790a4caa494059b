"""Figures for docs/sim.md: per task, the three camera views and the pad forces of one episode.

    python -m envs_mjx.pictures [--task NAME ...] [--out docs/img] [--seed 0]

Writes <out>/<task>_views.png (head, left wrist, right wrist at 32 x 32, the policy's input,
at reset and at the first frame with contact) and <out>/<task>_touch.png (per-pad normal and
tangential force magnitude, the contact label and the sub-stage count over one scripted episode).
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np


def episode_frames(task: str, seed: int = 0):
  import envs_mjx
  import envs_mjx.tasks as tasks_lib
  from envs_mjx import rollout
  env = envs_mjx.make(task)
  fn = rollout.batched_episode(env, False, True)
  _, frames = fn(rollout.episode_keys(seed, 1, tasks_lib.task_id(task)))
  return env, {k: np.asarray(v[0]) for k, v in frames.items()}


def plot_task(task: str, out: str, seed: int = 0) -> list[str]:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  from envs_mjx import scene

  env, fr = episode_frames(task, seed)
  t_contact = int(np.argmax(fr["contact"] > 0)) if fr["contact"].any() else len(fr["contact"]) // 2
  fig, axes = plt.subplots(2, 3, figsize=(7.5, 5.2))
  for row, (t, label) in enumerate(((0, "reset"), (t_contact, f"first contact (t = {t_contact})"))):
    for c, name in enumerate(scene.CAMERA_NAMES):
      ax = axes[row, c]
      ax.imshow(fr["images"][t, c], interpolation="nearest")
      ax.set_xticks([]), ax.set_yticks([])
      ax.set_title(f"{name}: {label}" if c == 0 else name, fontsize=8)
  fig.suptitle(f"{task}: 32 x 32 camera views", fontsize=10)
  fig.tight_layout()
  views = os.path.join(out, f"{task}_views.png")
  fig.savefig(views, dpi=110)
  plt.close(fig)

  f = fr["force6d"]
  tt = np.arange(f.shape[0]) * 0.04
  fig, (a1, a2, a3) = plt.subplots(3, 1, figsize=(7.5, 6), sharex=True)
  for p, name in enumerate(scene.PAD_NAMES):
    a1.plot(tt, np.linalg.norm(f[:, p, :3], axis=-1), label=name)
    a2.plot(tt, np.linalg.norm(f[:, p, 3:], axis=-1), label=name)
  a1.set_ylabel("normal |F| (N)"), a2.set_ylabel("tangential |F| (N)")
  a1.legend(fontsize=7, ncol=4)
  a3.fill_between(tt, 0, fr["contact"], step="post", alpha=0.3, label="contact label")
  a3.step(tt, fr["stage"] / max(1, env.n_stages), where="post", label="sub-stages done / total")
  a3.set_ylabel("label / stage"), a3.set_xlabel("time (s)")
  a3.legend(fontsize=7)
  fig.suptitle(f"{task}: pad forces over one scripted episode (stages: {' -> '.join(env.stage_names)})",
               fontsize=9)
  fig.tight_layout()
  touch = os.path.join(out, f"{task}_touch.png")
  fig.savefig(touch, dpi=110)
  plt.close(fig)
  return [views, touch]


def main(argv=None) -> int:
  import envs_mjx
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--task", nargs="*", default=None)
  p.add_argument("--out", default="docs/img")
  p.add_argument("--seed", type=int, default=0)
  a = p.parse_args(argv)
  os.makedirs(a.out, exist_ok=True)
  for t in a.task or envs_mjx.tasks():
    for path in plot_task(t, a.out, a.seed):
      print("wrote", path)
  return 0


if __name__ == "__main__":
  sys.exit(main())
