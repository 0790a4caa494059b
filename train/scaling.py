"""Data-parallel scaling of the train step (issue 5): samples/s on 1..N devices, strong and weak.

    python -m train.scaling --devices 1 2 4 8 --global-batch 256 --per-device-batch 32 --steps 50 \\
        --config sim --json runs/scaling.json

Strong scaling: the same global batch split over n devices (ideal: n x the 1-device samples/s).
Weak scaling: the same per-device batch (global = n x per-device; ideal: n x). Efficiency = measured /
ideal. The strong runs see identical batches and init, so their first-`steps` loss curves must agree
with the 1-device curve (max |diff| reported). Batches are staged on device before timing, so the
figure is the step, not the host pipeline; timing is wall clock over `steps - warmup` steps ended by
`block_until_ready`, after a compile + warm-up. Device counts above what is present are skipped.
CPU check: XLA_FLAGS=--xla_force_host_platform_device_count=4 python -m train.scaling --devices 1 2 4 \\
        --global-batch 8 --per-device-batch 2 --steps 6 --config sim_small --set expert_layers=1 ...
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import tempfile
import time

import jax
import numpy as np

from train import policy, sharding
from train.config import preset
from train.dataset import DemoDataset
from train.synthetic import write_synthetic_shards
from train.train_state import TrainState
from train.train_step import make_train_step
from train.optimizer import adamw


def run_one(cfg, tcfg, host_batches, n_devices: int, warmup: int) -> dict:
    """Train `len(host_batches)` steps on `n_devices`; returns samples/s and the loss per step."""
    mesh = sharding.make_mesh(n_devices)
    opt = adamw(tcfg.adamw())
    params = jax.device_get(policy.init_params(jax.random.PRNGKey(tcfg.seed), cfg))
    state = sharding.put_replicated(TrainState.create(params, opt, jax.random.PRNGKey(tcfg.seed + 1)), mesh)
    step = make_train_step(functools.partial(policy.loss, cfg=cfg), opt, mesh)
    batches = [sharding.put_batch(b, mesh) for b in host_batches]
    t0 = time.perf_counter()
    state, m = step(state, batches[0])
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    losses = [m["loss"]]
    for b in batches[1:warmup]:
        state, m = step(state, b)
        losses.append(m["loss"])
    jax.block_until_ready(m)
    t0 = time.perf_counter()
    for b in batches[warmup:]:
        state, m = step(state, b)
        losses.append(m["loss"])
    jax.block_until_ready(m)
    elapsed = time.perf_counter() - t0
    timed = len(batches) - warmup
    batch = host_batches[0]["actions"].shape[0]
    return {"devices": n_devices, "global_batch": batch, "per_device_batch": batch // n_devices,
            "compile_plus_first_step_s": compile_s, "step_ms": 1e3 * elapsed / max(timed, 1),
            "samples_per_s": batch * timed / max(elapsed, 1e-9),
            "loss": [float(x) for x in jax.device_get(losses)]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m train.scaling", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--global-batch", type=int, default=256, help="strong scaling: fixed global batch")
    p.add_argument("--per-device-batch", type=int, default=32, help="weak scaling: fixed per-device batch")
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--warmup", type=int, default=5, help="steps (incl. the compile) excluded from timing")
    p.add_argument("--config", default="sim")
    p.add_argument("--variant", default="Ex3")
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE", help="model config overrides")
    p.add_argument("--demos", default=None, help="demo folder (default: a synthetic one, same shapes)")
    p.add_argument("--json", default="runs/scaling.json")
    args = p.parse_args(argv)

    cfg = policy.with_overrides(policy.make_config(args.config, args.variant), args.set)
    tcfg = preset(args.config, "pretrain", steps=args.steps, warmup_steps=max(1, args.steps // 10))
    root = args.demos or write_synthetic_shards(tempfile.mkdtemp(prefix="scaling_demos_"), episodes=8,
                                                horizon=48, image_size=cfg.image_size,
                                                tasks=("stamp", "pick_place"))
    ds = DemoDataset(root, tactile_format=cfg.tactile_format if cfg.uses_touch else None)
    present = len(jax.local_devices())
    counts = [n for n in args.devices if n <= present]
    skipped = [n for n in args.devices if n > present]
    sample = lambda batch, s: ds.sample(np.random.default_rng([tcfg.seed, s]), batch, cfg.chunk, cfg.dual_stream)
    results = {"device": str(jax.local_devices()[0].device_kind), "platform": jax.default_backend(),
               "present": present, "skipped": skipped, "config": cfg.name, "variant": cfg.variant,
               "overrides": args.set, "steps": args.steps, "warmup": args.warmup, "strong": [], "weak": []}
    strong_batches = [sample(args.global_batch, s) for s in range(args.steps)]
    for n in counts:
        if args.global_batch % n == 0:
            results["strong"].append(run_one(cfg, tcfg, strong_batches, n, args.warmup))
        weak_batches = [sample(args.per_device_batch * n, s) for s in range(args.steps)]
        results["weak"].append(run_one(cfg, tcfg, weak_batches, n, args.warmup))
    for kind in ("strong", "weak"):
        rows = results[kind]
        if not rows:
            continue
        base = rows[0]
        for r in rows:
            ideal = base["samples_per_s"] * r["devices"] / base["devices"]
            r["efficiency"] = r["samples_per_s"] / ideal
            if kind == "strong":
                r["max_abs_loss_diff_vs_first"] = float(np.max(np.abs(np.array(r["loss"]) - np.array(base["loss"]))))
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    with open(args.json, "w") as f:
        json.dump(results, f, indent=1)
    print(f"{results['device']} x{present} ({results['platform']}), {cfg.name} {cfg.variant}, {args.steps} steps")
    print(f"{'kind':6} {'dev':>3} {'global':>6} {'per-dev':>7} {'step ms':>8} {'samples/s':>10} {'eff':>5} {'loss diff':>9}")
    for kind in ("strong", "weak"):
        for r in results[kind]:
            diff = f"{r['max_abs_loss_diff_vs_first']:.1e}" if "max_abs_loss_diff_vs_first" in r else "-"
            print(f"{kind:6} {r['devices']:>3} {r['global_batch']:>6} {r['per_device_batch']:>7} {r['step_ms']:>8.1f} "
                  f"{r['samples_per_s']:>10.1f} {r['efficiency']:>5.2f} {diff:>9}")
    if skipped:
        print(f"skipped device counts {skipped}: only {present} present")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
