"""Throughput: physics steps/s and camera frames/s per task and env count; first-jit time.

    python -m envs_mjx.bench [--task stamp pick_place ...] [--envs 1 64 1024] [--iters 5] [--json PATH]

Physics: a vmapped, jitted `Env.step` with cameras off (one control step = `substeps` physics
steps); reported as physics steps/s and control steps/s summed over envs. Cameras: the vmapped
renderer alone (3 cameras per env), reported as camera frames/s. First-jit time: compile + first
call of the vmapped step at the first env count.
"""
from __future__ import annotations

import argparse
import json
import sys
import time


def _timed(fn, *args, iters: int):
  import jax
  out = fn(*args)
  jax.block_until_ready(out)
  t0 = time.perf_counter()
  for _ in range(iters):
    out = fn(*args)
  jax.block_until_ready(out)
  return (time.perf_counter() - t0) / iters


def bench_task(name: str, counts, iters: int = 5, image_size: int = 32) -> dict:
  import jax
  import jax.numpy as jnp
  import envs_mjx
  from envs_mjx.env import HOME_ACTION

  env = envs_mjx.make(name, render=False, image_size=image_size)
  reset = jax.jit(jax.vmap(env.reset))
  step = jax.jit(jax.vmap(env.step))

  def cams(s):
    m = env.spec.apply(env.h, env.mx, s.params)
    return env.render(m, s.data, s.params)["images"]

  render = jax.jit(jax.vmap(cams))
  res = {"task": name, "substeps": env.cfg.substeps, "image_size": image_size, "by_envs": {}}
  t_task = time.perf_counter()
  for i, n in enumerate(counts):
    s = reset(jax.random.split(jax.random.PRNGKey(0), n))
    a = jnp.broadcast_to(jnp.asarray(HOME_ACTION), (n, 14))
    t0 = time.perf_counter()
    jax.block_until_ready(step(s, a))
    compile_s = time.perf_counter() - t0
    if i == 0:
      res["first_jit_s"] = compile_s
    dt = _timed(step, s, a, iters=iters)
    t0 = time.perf_counter()
    jax.block_until_ready(render(s))
    render_compile_s = time.perf_counter() - t0
    dr = _timed(render, s, iters=iters)
    res["by_envs"][str(n)] = {
        "physics_steps_per_s": n * env.cfg.substeps / dt, "control_steps_per_s": n / dt,
        "camera_frames_per_s": 3 * n / dr, "step_ms": 1e3 * dt, "render_ms": 1e3 * dr,
        "step_compile_s": compile_s, "render_compile_s": render_compile_s}
    print(f"  [{name}] {n} envs measured ({time.perf_counter() - t_task:.0f} s so far)", file=sys.stderr, flush=True)
  res["wall_s"] = time.perf_counter() - t_task
  return res


def main(argv=None) -> int:
  import jax
  import envs_mjx
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--task", nargs="*", default=None, help="default: all tasks")
  p.add_argument("--envs", nargs="*", type=int, default=[1, 64, 1024])
  p.add_argument("--iters", type=int, default=5)
  p.add_argument("--image-size", type=int, default=32)
  p.add_argument("--json", default=None, help="write the results here")
  a = p.parse_args(argv)
  tasks = a.task or list(envs_mjx.tasks())
  for t in tasks:
    if t not in envs_mjx.tasks():
      p.error(f"unknown task {t!r}; valid tasks: {', '.join(envs_mjx.tasks())}")
  dev = jax.devices()[0]
  out = {"device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}", "results": []}
  for t in tasks:
    r = bench_task(t, a.envs, a.iters, a.image_size)
    out["results"].append(r)
    print(f"{t}: first jit {r['first_jit_s']:.1f} s (task total {r['wall_s']:.0f} s)", flush=True)
    for n, v in r["by_envs"].items():
      print(f"  {n:>5s} envs: {v['physics_steps_per_s']:10.0f} physics steps/s  "
            f"{v['control_steps_per_s']:9.0f} control steps/s  {v['camera_frames_per_s']:9.0f} camera frames/s",
            flush=True)
    if a.json:  # after every task, so a run cut short keeps what it measured
      with open(a.json, "w") as f:
        json.dump(out, f, indent=1)
  return 0


if __name__ == "__main__":
  sys.exit(main())
