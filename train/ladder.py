"""The learnability ladder and the practitioner's comparisons: train variants on one demo folder, measure each.

    python -m train.ladder --demos DIR --out RUN/ladder --variants memorize privileged generalize [--steps N]

Every variant trains Ex0 (sim_small unless --config) from scratch on the demos of the selected tasks, then
reports the image-swap test (`train.image_sensitivity`) and closed-loop sub-stage rates with 95% Wilson CIs:
  memorize   16 demos per task, evaluated on the same 16 scenes (`EvalConfig.demo_seed`): proves the closed
             loop (normalization, action decoding, chunk execution) before generalization is asked;
  privileged all demos, the target object's pose as an extra input (`Config.privileged_dim`), unseen scenes:
             if it reaches and grasps and the pixel policy does not, perception is the bottleneck;
  generalize all demos, pixels only, unseen scenes;
and the other names of `VARIANTS` change one thing at a time against `generalize`. Rows are written to
OUT/ladder.json and OUT/ladder.md after every variant, so a cut-off run keeps what it finished (and a
finished variant is reused when the same command runs again).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

MEMORIZE_DEMOS = 16

# name -> (train demos per task (None = all), eval scenes "demos" | "unseen", model overrides, train overrides,
#          eval overrides)
VARIANTS = {
    "memorize": (MEMORIZE_DEMOS, "demos", {}, {}, {}),
    "memorize_conv": (MEMORIZE_DEMOS, "demos", {"vision_stem": "conv"}, {}, {}),
    "memorize_grip": (MEMORIZE_DEMOS, "demos", {"proprio": "grip"}, {}, {}),
    "memorize_grip_conv": (MEMORIZE_DEMOS, "demos", {"proprio": "grip", "vision_stem": "conv"}, {}, {}),
    "memorize_grip_aux": (MEMORIZE_DEMOS, "demos", {"proprio": "grip", "aux_privileged": 1.0}, {}, {}),
    "memorize_grip_open": (MEMORIZE_DEMOS, "demos", {"proprio": "grip", "cross_gate_open": True}, {}, {}),
    "memorize_grip_aux_open": (MEMORIZE_DEMOS, "demos", {"proprio": "grip", "aux_privileged": 1.0,
                                                         "cross_gate_open": True}, {}, {}),
    "memorize_recipe": (MEMORIZE_DEMOS, "demos", {"proprio": "grip", "aux_privileged": 1.0, "cross_gate_open": True,
                                                  "image_norm": "standard"}, {}, {}),
    "memorize_recipe_full": (MEMORIZE_DEMOS, "demos", {"aux_privileged": 1.0, "cross_gate_open": True,
                                                       "image_norm": "standard"}, {}, {}),
    "memorize_privileged": (MEMORIZE_DEMOS, "demos", {"privileged_dim": -1}, {}, {}),
    "memorize_noproprio": (MEMORIZE_DEMOS, "demos", {"proprio": "none"}, {}, {}),
    "privileged": (None, "unseen", {"privileged_dim": -1}, {}, {}),
    "generalize": (None, "unseen", {}, {}, {}),
    "conv": (None, "unseen", {"vision_stem": "conv"}, {}, {}),
    "grip": (None, "unseen", {"proprio": "grip"}, {}, {}),
    "privileged_grip": (None, "unseen", {"privileged_dim": -1, "proprio": "grip"}, {}, {}),
    "grip_aux": (None, "unseen", {"proprio": "grip", "aux_privileged": 1.0}, {}, {}),
    "grip_conv_aux": (None, "unseen", {"proprio": "grip", "vision_stem": "conv", "aux_privileged": 1.0}, {}, {}),
    "grip_open": (None, "unseen", {"proprio": "grip", "cross_gate_open": True}, {}, {}),
    "grip_aux_open": (None, "unseen", {"proprio": "grip", "aux_privileged": 1.0, "cross_gate_open": True}, {}, {}),
    "privileged_open": (None, "unseen", {"privileged_dim": -1, "proprio": "grip", "cross_gate_open": True}, {}, {}),
    "recipe": (None, "unseen", {"proprio": "grip", "aux_privileged": 1.0, "cross_gate_open": True,
                                "image_norm": "standard"}, {}, {}),
    "recipe_conv": (None, "unseen", {"proprio": "grip", "aux_privileged": 1.0, "cross_gate_open": True,
                                     "image_norm": "standard", "vision_stem": "conv"}, {}, {}),
    "recipe_full": (None, "unseen", {"aux_privileged": 1.0, "cross_gate_open": True, "image_norm": "standard"}, {}, {}),
    "grip_conv": (None, "unseen", {"proprio": "grip", "vision_stem": "conv"}, {}, {}),
    "grip_shift": (None, "unseen", {"proprio": "grip"}, {"aug_shift": 2}, {}),
    "grip_conv_shift_ema": (None, "unseen", {"proprio": "grip", "vision_stem": "conv"},
                            {"aug_shift": 2, "ema_decay": 0.999}, {}),
    "shift": (None, "unseen", {}, {"aug_shift": 2}, {}),
    "ema": (None, "unseen", {}, {"ema_decay": 0.999}, {}),
    "state_noise": (None, "unseen", {}, {"state_noise": 0.5}, {}),
    "conv_shift_ema": (None, "unseen", {"vision_stem": "conv"}, {"aug_shift": 2, "ema_decay": 0.999}, {}),
    "exec1": (None, "unseen", {}, {}, {"exec_steps": 1}),
    "exec8": (None, "unseen", {}, {}, {"exec_steps": 8}),
}


def _privileged_dim() -> int:
    from envs_mjx.task import PRIVILEGED_DIM
    return PRIVILEGED_DIM


def _parse_define(text: str):
    """`NAME:base=VARIANT,field=value,...` -> (name, variant tuple): a variant of an existing one, with model,
    train (`steps`, `batch_size`, `lr`, `ema_decay`, `aug_shift`, `state_noise`, `state_dropout`, ...) or eval
    (`exec_steps`) fields overridden."""
    from atvla_jax.config import Config
    from train.config import TrainConfig
    name, _, rest = text.partition(":")
    items = dict(kv.split("=", 1) for kv in rest.split(",") if kv)
    n, scenes, model, train, ev = VARIANTS[items.pop("base", "generalize")]
    model, train, ev = dict(model), dict(train), dict(ev)
    model_fields = {f.name: f for f in dataclasses.fields(Config)}
    train_fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    for k, v in items.items():
        if k == "demos":
            n = None if v == "all" else int(v)
        elif k == "scenes":
            scenes = v
        elif k == "exec_steps":
            ev[k] = int(v)
        elif k in model_fields:
            kind = type(getattr(Config(), k))
            model[k] = v.lower() in ("1", "true") if kind is bool else kind(v)
        elif k in train_fields:
            kind = type(getattr(TrainConfig(), k))
            train[k] = kind(v)
        else:
            raise SystemExit(f"--define {text}: unknown field {k!r}")
    return name, (n, scenes, model, train, ev)


def run_variant(name: str, spec, a, out: str) -> dict:
    from train import policy, sharding
    from train.closed_loop import evaluate_models
    from train.config import preset
    from train.dataset import DemoDataset
    from train.evaluate import EvalConfig
    from train.metrics import read_jsonl
    from train.trainer import train_stage

    n, scenes, model_over, train_over, eval_over = spec
    model_over = {k: (_privileged_dim() if (k == "privileged_dim" and v == -1) else v) for k, v in model_over.items()}
    cfg = dataclasses.replace(policy.make_config(a.config, "Ex0"), **model_over)
    tcfg = preset(a.config, "pretrain", **{"steps": a.steps, "batch_size": a.batch, "lr": a.lr,
                                           "warmup_steps": min(200, a.steps // 10), "log_every": 100, "ckpt_every": 0,
                                           "seed": a.seed, **train_over})
    ds = DemoDataset(a.demos, tasks=a.tasks, tactile_format=None, relative_chunk=cfg.chunk, episodes=n,
                     privileged=cfg.reads_privileged)
    folder = os.path.join(out, name)
    t0 = time.perf_counter()
    train_stage(os.path.join(folder, "model"), cfg, tcfg, ds, sharding.make_mesh(a.devices), progress=not a.no_progress,
                desc=name)
    t_train = time.perf_counter() - t0
    logged = read_jsonl(os.path.join(folder, "model", "metrics.jsonl"))
    rows = [r for r in logged if "action_loss" in r]
    # the stage logged the image-swap test at its final checkpoint (train.trainer.SWAP_FRAMES demo frames)
    sens = {k[len("swap_"):]: v for k, v in [r for r in logged if "swap_image_mm" in r][-1].items() if k != "step"}
    episodes = min(ds.num_episodes // len(ds.tasks), a.episodes) if scenes == "demos" else a.episodes
    ecfg = EvalConfig(episodes=episodes, batch=min(a.eval_batch, episodes), seed=1000 + a.seed,
                      demo_seed=ds.manifest["seed"] if scenes == "demos" else None,
                      exec_steps=eval_over.get("exec_steps", a.exec_steps))
    t0 = time.perf_counter()
    ev = evaluate_models([os.path.join(folder, "model")], a.eval_tasks or ds.tasks, ecfg, os.path.join(folder, "eval"),
                         progress=not a.no_progress)[0]
    return {"variant": name, "train_demos_per_task": ds.num_episodes // len(ds.tasks), "scenes": scenes,
            "model": model_over, "train": dataclasses.asdict(tcfg), "exec_steps": ecfg.exec_steps,
            "loss_first": rows[0]["action_loss"], "loss_last": rows[-1]["action_loss"],
            "samples_per_s": rows[-1].get("samples_per_s"), "train_s": round(t_train, 1),
            "eval_s": round(time.perf_counter() - t0, 1), "sensitivity": sens,
            "tasks": {t: r["none"] for t, r in ev["tasks"].items()}}


def markdown(rows: list[dict]) -> str:
    lines = ["| variant | demos/task | scenes | exec | loss | image mm | noise mm | target mm | task: sub-stages |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        s = r["sensitivity"]
        stages = "; ".join(f"{t}: " + ", ".join(f"{x['name']} {x['rate']:.2f} [{x['ci95'][0]:.2f}, {x['ci95'][1]:.2f}]"
                                                for x in v["stages"]) + f" (n={v['stages'][0]['episodes']})"
                           for t, v in r["tasks"].items())
        lines.append(f"| {r['variant']} | {r['train_demos_per_task']} | {r['scenes']} | {r['exec_steps']} | "
                     f"{r['loss_last']:.3f} | {s['image_mm']:.1f} | {s['noise_mm']:.1f} | {s['target_mm']:.1f} | {stages} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--demos", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--variants", nargs="+", default=["memorize", "privileged", "generalize"],
                   help=f"of {', '.join(VARIANTS)} or names given with --define")
    p.add_argument("--define", nargs="+", default=[], metavar="NAME:base=V,field=value",
                   help="extra variants, e.g. big:base=conv,steps=20000,image_size=64")
    p.add_argument("--tasks", nargs="+", default=None, help="demo tasks to train on (default: all in the folder)")
    p.add_argument("--eval-tasks", nargs="+", default=None, help="default: the training tasks")
    p.add_argument("--config", default="sim_small")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=200, help="closed-loop episodes per task (unseen scenes)")
    p.add_argument("--eval-batch", type=int, default=200)
    p.add_argument("--exec-steps", type=int, default=4)
    p.add_argument("--devices", type=int, default=1)
    p.add_argument("--compile-cache", default=os.environ.get("JAX_COMPILATION_CACHE_DIR", ".jax_cache"))
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    for text in a.define:
        name, spec = _parse_define(text)
        VARIANTS[name] = spec
    unknown = [v for v in a.variants if v not in VARIANTS]
    if unknown:
        p.error(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    from train.main import setup_jax
    setup_jax(a)
    os.makedirs(a.out, exist_ok=True)
    path = os.path.join(a.out, "ladder.json")
    rows = json.load(open(path))["rows"] if os.path.exists(path) else []
    for name in a.variants:
        if any(r["variant"] == name for r in rows):
            print(f"[ladder] {name}: reusing the finished row")
            continue
        print(f"[ladder] {name}: {VARIANTS[name]}", flush=True)
        rows.append(run_variant(name, VARIANTS[name], a, a.out))
        with open(path, "w") as f:
            json.dump({"args": vars(a), "rows": rows}, f, indent=1)
        with open(os.path.join(a.out, "ladder.md"), "w") as f:
            f.write(markdown(rows))
        print(markdown(rows), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
