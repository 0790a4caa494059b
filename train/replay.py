"""Replay: the demos' recorded actions stepped open loop from the demos' own reset keys.

    python -m train.replay --demos DIR [--tasks T ...] [--episodes N] [--json PATH]

The first rung of the learnability ladder: a policy that reproduced the demo actions exactly, without
seeing anything, would succeed this often. Episode i of task T is reset from the key `envs_mjx.generate`
used (`envs_mjx.rollout.episode_keys(seed, n, salt=task_id(T))[i]`) and the recorded 14-D targets are
fed to `Env.step` in order. The env is rebuilt with the manifest's image size and horizon and with
`render=False`: rendering only fills `obs["images"]` and consumes no randomness (the touch-noise key
is split the same way either way), so the physics, the touch and the flags are those of the demos.

Which flags count. `envs_mjx.rollout.record_frame` stores the `success` of the observation *before*
each action, so the last frame holds the flags after T - 1 of the T actions; the flags after the last
action (the final state, which `run_chunked` returned and closed-loop eval scores) were never written.
Flags are sticky and ordered, so the final flags are a superset of the last frame's. Hence three rows
of counts per sub-stage:
- `scripted`: the recorded flags at the last frame (after T - 1 actions);
- `replay`: the replayed flags at that same frame; `ratio` = replay / scripted compares like with
  like, and is 1 with every flag equal when the replay is exact;
- `replay_final`: the flags of the replayed final state (after all T actions); when the replay is
  exact these are the scripted episodes' final flags, the number a closed-loop eval at the demos'
  horizon (`--on-demos`) should be held against.
Determinism: per episode, the max |replayed - recorded| measured state over all frames, and the
number of frames whose flags differ. The env is deterministic (regenerating the demos gives the same
bits), but the replay is a different XLA program (no controller in it), and XLA may round it
differently (fusion, FMA contraction): the states agree bit for bit in small batches, while at the
64-wide batches of the 128-episode demos about half the episodes pick up ulp-sized differences from
mid-episode on (pick_place: frames 36-70), which contact dynamics grow to mm, rarely to a non-finite state. So a replay success
rate measures the demo actions under float-level perturbation, and episodes whose replay went
non-finite are listed. A stage counts when it and all earlier ones were reached
(`train.evaluate.summarize`, the eval tables' convention); 95% Wilson intervals.
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time

import envs_mjx  # first: its import sets the XLA:CPU workaround before JAX starts a backend
import jax
import jax.numpy as jnp
import numpy as np

REPLAY_FIELDS = ("action", "state", "success")


def replay_episode(env, key, actions):
    """One episode of recorded `actions` [T, 14] from `env.reset(key)` (vmap it).

    Returns (final State, frames {"state": [T, 14], "success": [T, n_stages]}), each frame recorded
    before its action, as `record_frame` records the demos.
    """
    def body(state, action):
        frame = {"state": state.obs["state"], "success": state.success}
        return env.step(state, action), frame

    return jax.lax.scan(body, env.reset(key), actions)


@functools.lru_cache(maxsize=None)
def batched_replay(env):
    """A jitted `(keys [n, 2], actions [n, T, 14]) -> (final success [n, n_stages], frames [n, T, ...])`."""
    def one(key, actions):
        final, frames = replay_episode(env, key, actions)
        return final.success, frames

    return jax.jit(jax.vmap(one))


@functools.lru_cache(maxsize=None)
def replay_env(task: str, image_size: int, horizon: int):
    """The env as `envs_mjx.generate` built it, without rendering (one per setting, so one compile)."""
    return envs_mjx.make(task, image_size=image_size, horizon=horizon, render=False)


def load_demos(demos_dir: str, task: str, episodes: int | None = None) -> tuple[dict, dict, int]:
    """(manifest, {"action", "state", "success"} [n, T, ...] of the first `episodes` episodes, chunk).

    `chunk` is the episodes per shard, the vmap width `envs_mjx.generate` ran.
    """
    with open(os.path.join(demos_dir, "manifest.json")) as f:
        manifest = json.load(f)
    shards = [s for s in manifest["shards"] if s["task"] == task]
    if not shards:
        raise ValueError(f"no shards of task {task!r} in {demos_dir} (tasks: {', '.join(manifest['tasks'])})")
    parts = {k: [] for k in REPLAY_FIELDS}
    total = 0
    for s in shards:  # the manifest lists a task's shards in episode order
        if episodes is not None and total >= episodes:
            break
        with np.load(os.path.join(demos_dir, s["file"])) as z:
            for k in REPLAY_FIELDS:
                parts[k].append(z[k])
        total += s["episodes"]
    arrays = {k: np.concatenate(v)[:episodes] for k, v in parts.items()}
    return manifest, arrays, shards[0]["episodes"]


def run_replay(env, keys, actions, chunk: int) -> tuple[np.ndarray, dict]:
    """Replay `actions` [n, T, 14] from `keys` [n, 2] in chunks of `chunk` envs (the last one padded, so
    one compile serves all); returns (final success [n, n_stages], frames {name: [n, T, ...]}) on the host."""
    fn = batched_replay(env)
    finals, frames = [], []
    n_all = actions.shape[0]
    for start in range(0, n_all, chunk):
        k, a = keys[start:start + chunk], jnp.asarray(actions[start:start + chunk])
        n = k.shape[0]
        if n < chunk:
            k = jnp.concatenate([k, jnp.repeat(k[-1:], chunk - n, 0)])
            a = jnp.concatenate([a, jnp.repeat(a[-1:], chunk - n, 0)])
        success, fr = jax.device_get(fn(k, a))
        finals.append(np.asarray(success)[:n])
        frames.append({name: np.asarray(x)[:n] for name, x in fr.items()})
    return np.concatenate(finals), {name: np.concatenate([f[name] for f in frames]) for name in frames[0]}


def replay_task(demos_dir: str, task: str, episodes: int | None = None) -> dict:
    """Replay the recorded actions of `task`'s demos in `demos_dir` (the first `episodes`, default all).

    Returns {"task", "episodes", "horizon", "seed", "task_id", "stage_names", "scripted", "replay",
    "replay_final" (each a list of {"name", "successes", "episodes", "rate", "ci95"} per sub-stage), "ratio"
    [n_stages] (replay / scripted successes, None where scripted has none), "state_max_abs_diff" [n] per
    episode (None where the replayed state went non-finite), "max_state_abs_diff" (over the finite ones),
    "exact_episodes" (bit-identical states), "nonfinite_episodes" [indices], "flag_mismatch_frames" [n] per
    episode, "seconds"} (module docstring).
    """
    from envs_mjx.rollout import episode_keys
    from train.evaluate import summarize

    t0 = time.perf_counter()
    manifest, demo, chunk = load_demos(demos_dir, task, episodes)
    n = demo["action"].shape[0]
    tid = manifest["task_ids"][task]
    env = replay_env(task, manifest["image_size"], manifest["horizon"])
    keys = episode_keys(manifest["seed"], n, salt=tid)
    final, frames = run_replay(env, keys, demo["action"], chunk)  # generate's vmap width, for the same numerics
    recorded = demo["success"].astype(bool)
    stage_names = list(env.stage_names)
    scripted = summarize(recorded[:, -1], stage_names, {})["stages"]
    replay = summarize(frames["success"][:, -1], stage_names, {})["stages"]
    replay_final = summarize(final, stage_names, {})["stages"]
    state_diff = np.abs(frames["state"].astype(np.float64) - demo["state"]).max(axis=(1, 2))
    blown_up = ~np.isfinite(state_diff)  # the replayed physics went non-finite (the demos' state never is)
    mismatch = np.any(frames["success"] != recorded, axis=-1).sum(-1)
    return {"task": task, "episodes": n, "horizon": int(demo["action"].shape[1]), "seed": manifest["seed"],
            "task_id": tid, "stage_names": stage_names, "scripted": scripted, "replay": replay,
            "replay_final": replay_final,
            "ratio": [r["successes"] / s["successes"] if s["successes"] else None for r, s in zip(replay, scripted)],
            "state_max_abs_diff": [None if b else float(x) for x, b in zip(state_diff, blown_up)],
            "max_state_abs_diff": float(state_diff[~blown_up].max(initial=0.0)),
            "exact_episodes": int(np.sum(state_diff == 0)), "nonfinite_episodes": np.flatnonzero(blown_up).tolist(),
            "flag_mismatch_frames": mismatch.astype(int).tolist(), "seconds": round(time.perf_counter() - t0, 1)}


def _cell(stage: dict) -> str:
    lo, hi = stage["ci95"]
    return f"{stage['successes']}/{stage['episodes']} = {stage['rate']:.2f} [{lo:.2f}, {hi:.2f}]"


def markdown_table(results: list[dict]) -> str:
    """One row per (task, sub-stage): scripted, replayed (same frame), ratio, replayed final."""
    lines = ["| task | sub-stage | scripted (last frame) | replay (same frame) | replay / scripted "
             "| replay final (after last action) |", "|---|---|---|---|---|---|"]
    for r in results:
        for s, p, ratio, f in zip(r["scripted"], r["replay"], r["ratio"], r["replay_final"]):
            lines.append(f"| {r['task']} | {s['name']} | {_cell(s)} | {_cell(p)} | "
                         f"{'n/a' if ratio is None else f'{ratio:.3f}'} | {_cell(f)} |")
    lines.append("")
    for r in results:
        flags = [i for i, m in enumerate(r["flag_mismatch_frames"]) if m > 0]
        far = sum(d is not None and d > 1e-3 for d in r["state_max_abs_diff"])
        lines.append(f"- {r['task']}: {r['episodes']} episodes x {r['horizon']} steps (seed {r['seed']}); replayed state "
                     f"bit-identical in {r['exact_episodes']}, > 1 mm/mrad off in {far}, max |replayed - recorded| = "
                     f"{r['max_state_abs_diff']:.3g} over the finite ones; non-finite: {r['nonfinite_episodes'] or 'none'}; "
                     f"flags differ in episodes {flags or 'none'}; {r['seconds']:.0f} s")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m train.replay", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 2)[2])
    p.add_argument("--demos", required=True, help="demo folder (envs_mjx.generate output)")
    p.add_argument("--tasks", nargs="+", default=None, help="tasks to replay (default: every task of the manifest)")
    p.add_argument("--episodes", type=int, default=None, help="the first N episodes per task (default: all)")
    p.add_argument("--json", default=None, help="write the results here")
    a = p.parse_args(argv)
    with open(os.path.join(a.demos, "manifest.json")) as f:
        tasks = a.tasks or json.load(f)["tasks"]
    results = [replay_task(a.demos, t, a.episodes) for t in tasks]
    print(markdown_table(results))
    if a.json:
        os.makedirs(os.path.dirname(os.path.abspath(a.json)), exist_ok=True)
        with open(a.json, "w") as f:
            json.dump({"demos": a.demos, "results": results}, f, indent=1)
        print(f"[replay] wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
