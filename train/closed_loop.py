"""Closed-loop evaluation of trained checkpoints on MJX tasks: builds envs, compiles, runs, writes tables."""
from __future__ import annotations

import os
import time

import envs_mjx
from tqdm import tqdm

from train.evaluate import EvalConfig, evaluate_task, make_rollout, touch_modes
from train.report import markdown_table, write_results
from train.trainer import load_policy


def evaluate_models(paths: list[str], tasks: list[str], ecfg: EvalConfig, out: str, *, touch=None,
                    progress: bool = True) -> list[dict]:
    """Evaluate every checkpoint of `paths` on every task of `tasks`; print and write the table to `out`."""
    policies = [(p, load_policy(p)) for p in paths]
    evals = [{"label": f"{os.path.basename(os.path.normpath(p))} ({lp.cfg.variant})", "path": p,
              "variant": lp.cfg.variant, "config": lp.cfg.name, "train_steps": lp.meta["step"], "tasks": {}}
             for p, lp in policies]
    modes_of = [{m: k for m, k in touch_modes(lp.cfg, ecfg).items() if touch is None or m in touch or m == "none"}
                for _, lp in policies]
    total = len(tasks) * sum(len(m) for m in modes_of) * ecfg.episodes
    bar = tqdm(total=total, desc="eval episodes", disable=not progress, dynamic_ncols=True)
    timings = {}
    for ti, task in enumerate(tasks):
        env = envs_mjx.make(task, image_size=policies[0][1].cfg.image_size)
        for e, (_, lp), modes in zip(evals, policies, modes_of):
            t0 = time.perf_counter()
            rollout = make_rollout(env, lp.cfg, ecfg, lp.stats)
            e["tasks"][task] = evaluate_task(rollout, lp.params, env, ti, ecfg, modes, progress=bar)
            timings[f"{task}/{e['label']}"] = round(time.perf_counter() - t0, 1)
    bar.close()
    meta = {"episodes per row": ecfg.episodes, "horizon": ecfg.horizon or "task default",
            "exec_steps": ecfg.exec_steps, "slow_ratio (gate active, dual-stream variants)": ecfg.slow_ratio,
            "dropout_p": ecfg.dropout_p, "seed": ecfg.seed, "seconds (compile + run) per task/model": timings}
    js, md = write_results(out, evals, meta)
    print(markdown_table(evals))
    print(f"[eval] wrote {js} and {md}")
    return evals
