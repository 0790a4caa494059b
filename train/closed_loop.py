"""Closed-loop evaluation of trained checkpoints on MJX tasks: builds envs, compiles, runs, writes tables."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time

import envs_mjx
import envs_mjx.tasks as tasks_lib
from tqdm import tqdm

from train import policy
from train.evaluate import EvalConfig, evaluate_task, make_rollout, task_salt, touch_modes
from train.report import markdown_table, write_results
from train.trainer import load_policy


def with_compute(lp, overrides=()):
    """`lp` run with its compute options and the "FIELD=VALUE" `overrides` of `config.Compute` (e.g. `euler_steps=2`,
    `fuse_expert=true`, `dtype=bfloat16`), its params in the form that compute reads: cast to its dtype (bf16 weights,
    as served: f32 weights would promote every bf16 matmul back to f32), then `serving_params`."""
    if not overrides:
        return lp
    import jax.numpy as jnp

    from atvla_jax.policy import cast_params
    from atvla_jax.serving_params import serving_params
    compute = policy.with_overrides(lp.compute, overrides)
    params = lp.params if compute.dtype == lp.compute.dtype else cast_params(lp.params, jnp.dtype(compute.dtype))
    return dataclasses.replace(lp, compute=compute, params=serving_params(params, compute))


def evaluate_models(paths: list[str], tasks: list[str], ecfg: EvalConfig, out: str, *, touch=None,
                    progress: bool = True, video: int = 0, video_view: str = "auto", compute=()) -> list[dict]:
    """Evaluate every checkpoint of `paths` on every task of `tasks`; print and write the table to `out`.

    `compute`: "FIELD=VALUE" overrides of every checkpoint's `config.Compute` (`with_compute`), e.g.
    ("euler_steps=2",) to serve with fewer Euler steps.

    `video` N > 0: also write N episode videos per task and model to `out/videos` (train/video.py; `video_view`:
    the backend of their third-person panel, auto | raycast | mujoco | off). The summary
    figure (success per sub-stage with CIs, per model; train/eval_figure.py) goes to `out/summary.png`."""
    policies = [(p, with_compute(load_policy(p), compute)) for p in paths]
    evals = [{"label": f"{os.path.basename(os.path.normpath(p))} ({policy.variant_name(lp.cfg)})", "path": p,
              "variant": lp.cfg.variant, "config": lp.cfg.name, "train_steps": lp.meta["step"],
              **({"compute": list(compute)} if compute else {}), "tasks": {}}
             for p, lp in policies]
    modes_of = [{m: k for m, k in touch_modes(lp.cfg, ecfg).items() if touch is None or m in touch or m == "none"}
                for _, lp in policies]
    total = len(tasks) * sum(len(m) for m in modes_of) * ecfg.episodes
    bar = tqdm(total=total, desc="eval episodes", disable=not progress, dynamic_ncols=True)
    timings = {}
    for task in tasks:
        envs = {}  # one env per camera size the models read: a 64-px model is evaluated on 64-px images
        physics = tasks_lib.physics_key(task)  # a revision of the task's physics makes its parts new
        for e, (path, lp), modes in zip(evals, policies, modes_of):
            size = lp.cfg.image_size
            if size not in envs:
                envs[size] = envs_mjx.make(task, image_size=size)
            env = envs[size]
            index = task_salt(task, ecfg.demo_seed)  # the task's episodes, whatever else is evaluated with it
            if video > 0:
                from train.video import write_videos
                files = write_videos(env, lp, ecfg, task, index, e["label"], video, os.path.join(out, "videos"),
                                     video_view)
                print(f"[eval] videos: {', '.join(files)}")
            # finished (model, task) parts are kept, so a run cut off by a time limit resumes
            tag = json.dumps([os.path.abspath(path), lp.meta["step"], lp.meta["sha256"], task, index,
                              dataclasses.asdict(ecfg), modes] + ([sorted(compute)] if compute else [])
                             + ([physics] if physics else []), sort_keys=True)
            part = os.path.join(out, "parts", hashlib.sha256(tag.encode()).hexdigest()[:16] + ".json")
            if os.path.exists(part):
                e["tasks"][task] = json.load(open(part))
                bar.update(len(modes) * ecfg.episodes)
                continue
            t0 = time.perf_counter()
            rollout = make_rollout(env, lp.cfg, ecfg, lp.stats, compute=lp.compute)
            e["tasks"][task] = evaluate_task(rollout, lp.params, env, index, ecfg, modes, progress=bar)
            timings[f"{task}/{e['label']}"] = round(time.perf_counter() - t0, 1)
            os.makedirs(os.path.dirname(part), exist_ok=True)
            with open(part, "w") as f:
                json.dump(e["tasks"][task], f)
    bar.close()
    meta = {"episodes per row": ecfg.episodes, "horizon": ecfg.horizon or "task default",
            "exec_steps": ecfg.exec_steps, "exec_steps_held": ecfg.exec_steps_held, "held_switch": ecfg.held_switch,
            "temporal_ensemble": ecfg.temporal_ensemble, "samples": ecfg.samples,
            "slow_ratio (gate active, dual-stream variants)": ecfg.slow_ratio,
            "dropout_p": ecfg.dropout_p, "seed": ecfg.seed, "seconds (compile + run) per task/model": timings}
    js, md = write_results(out, evals, meta)
    print(markdown_table(evals))
    print(f"[eval] wrote {js} and {md}")
    if any(e["tasks"] for e in evals):
        from train.eval_figure import summary_figure
        print(f"[eval] wrote {summary_figure(evals, os.path.join(out, 'summary.png'))}")
    return evals
