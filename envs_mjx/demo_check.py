"""Scripted-controller check: per-sub-stage success rates over N episodes.

    python -m envs_mjx.demo_check --task stamp --episodes 256 --seed 0 [--blind] [--json]
    python -m envs_mjx.demo_check --task pick_place --episodes 2 --video 1 [--video-dir runs/demo_check/videos]

All episodes run as vmapped batches of `--chunk` envs (default: all N in one batch). `--video K` also writes
the first K of those episodes (same keys) as MP4 (GIF without PyAV), drawn as the policy videos of
`train.main eval --video` are (envs_mjx/episode_video.py, with the third-person view of envs_mjx/third_person.py);
the oracle has no gate, so that row reads n/a.
"""
from __future__ import annotations

import argparse
import json
import sys
import time


def check(task: str, episodes: int, seed: int, blind: bool = False, chunk: int | None = None) -> dict:
  """{"task", "blind", "episodes", "stages": {name: success rate}} of the scripted controller."""
  import envs_mjx
  from envs_mjx import rollout
  env = envs_mjx.make(task, render=False)
  import envs_mjx.tasks as tasks_lib
  success = rollout.run_chunked(env, seed, episodes, chunk or episodes, blind=blind, salt=tasks_lib.task_id(task))
  rates = success.mean(0)
  return {"task": task, "blind": blind, "episodes": episodes,
          "stages": {n: float(r) for n, r in zip(env.stage_names, rates)}}


def write_videos(task: str, videos: int, seed: int, out: str, blind: bool = False, view: str = "auto") -> list[str]:
  """Record the first `videos` scripted episodes of `check(task, ..., seed)` (with cameras) and write one video
  each under `out` (<task>_scripted_<touch|blind>_ep<i>_<success|failure>.mp4); returns the files. `view`: the
  third-person panel's backend (envs_mjx/third_person.py: auto | raycast | mujoco), or "off"."""
  import jax
  import numpy as np

  import envs_mjx
  import envs_mjx.tasks as tasks_lib
  from envs_mjx import episode_video, rollout, third_person
  env = envs_mjx.make(task)
  keys = rollout.episode_keys(seed, videos, tasks_lib.task_id(task))
  record = lambda s, a: {**rollout.record_frame(s, a), "qpos": s.data.qpos}  # noqa: E731  (+ qpos: the view)
  states, frames = jax.device_get(jax.jit(jax.vmap(lambda k: rollout.episode(env, k, blind, record)))(keys))
  reached = np.asarray(states.success)  # [K, n_stages]
  size = episode_video.third_person_size(frames["images"].shape[-2])
  views, caption = third_person.episode_views(env, states.params, frames["qpos"], size, view)
  label = f"scripted {'blind' if blind else 'touch'}"
  return [episode_video.write_episode(out, task, label, i, {k: np.asarray(v[i]) for k, v in frames.items()},
                                      reached[i], env.stage_names, views[i], caption) for i in range(videos)]


def main(argv=None) -> int:
  import envs_mjx
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--task", required=True, help=f"one of: {', '.join(envs_mjx.tasks())}")
  p.add_argument("--episodes", type=int, default=64)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--blind", action="store_true", help="touch replaced by the controller's nominal values")
  p.add_argument("--chunk", type=int, default=None, help="envs per batch (default: all episodes)")
  p.add_argument("--json", action="store_true", help="print one JSON object")
  p.add_argument("--video", type=int, default=0, metavar="K",
                 help="also write the first K episodes as videos (one more compile, with cameras)")
  p.add_argument("--video-dir", default="runs/demo_check/videos", help="folder of the videos")
  p.add_argument("--video-view", default="auto", choices=["auto", "raycast", "mujoco", "off"],
                 help="the videos' third-person panel (envs_mjx/third_person.py; auto = MuJoCo's GL renderer when "
                      "MUJOCO_GL is egl/osmesa/glfw and works, else our ray caster)")
  a = p.parse_args(argv)
  if a.task not in envs_mjx.tasks():
    p.error(f"unknown task {a.task!r}; valid tasks: {', '.join(envs_mjx.tasks())}")
  for flag, value, low in (("--episodes", a.episodes, 1), ("--chunk", a.chunk, 1), ("--seed", a.seed, 0),
                           ("--video", a.video, 0)):
    if value is not None and value < low:
      p.error(f"{flag} {value}: expected an integer >= {low}")
  t0 = time.time()
  res = check(a.task, a.episodes, a.seed, a.blind, a.chunk)
  if a.json:
    print(json.dumps(res))
  else:
    mode = "blind" if a.blind else "touch"
    print(f"{a.task} ({mode}, {a.episodes} episodes, seed {a.seed}, {time.time() - t0:.0f} s)")
    for name, r in res["stages"].items():
      print(f"  {name:<16s} {100 * r:6.1f} %")
  if a.video > 0:
    for path in write_videos(a.task, a.video, a.seed, a.video_dir, a.blind, a.video_view):
      print("wrote", path, file=sys.stderr if a.json else sys.stdout)
  return 0


if __name__ == "__main__":
  sys.exit(main())
