"""What each serving option costs in action accuracy: its actions against the reference sampler's on the same noise.

    python -m atvla_jax.bench.serving_accuracy [--config sim_small] [--device cpu|gpu] [--obs 256] [--batch 32]
        [--json PATH]
    python -m train.serving_accuracy --model checkpoints/vanilla_sim_small [--demos runs/acc_demos] ...  (a checkpoint)

Every option (`OPTIONS`: a `config.Compute` each: bf16, the fused expert, int8 weights, fewer Euler steps and
their combinations, the slow stream's attention through `jax.nn.dot_product_attention` or cuDNN (GPU only), its
dense layers as FP8 GEMMs (`fp8`), alone and with cuDNN) runs
`policy.policy_apply` (both streams, the option's compute) on the same observations with the same keys, so the
same noise, as the two references: f32 with the config's flow steps, and bf16 with them. Errors are |actions -
reference actions| over every sample, chunk step and action dim, in normalized action units: the model's actions
are normalized by the training data's per-dim std, so this is the error in units of the action std. Reported per
option: max, mean and the mean over the first 4 chunk steps (what an eval executes).

This module's CLI uses random weights with non-zero adaLN gates (at adaLN-Zero init every block is the identity
and no option could err); `train.serving_accuracy` runs the same measure on a checkpoint and demo frames.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time

# name -> Compute fields; "f32" and "bf16" are the two references
OPTIONS = {
    "f32": {},
    "bf16": {"dtype": "bfloat16"},
    "f32 fused": {"fuse_expert": True},
    "f32 int8": {"expert_weights": "int8"},
    "f32 3 steps": {"euler_steps": 3},
    "f32 2 steps": {"euler_steps": 2},
    "f32 1 step": {"euler_steps": 1},
    "bf16 fused": {"dtype": "bfloat16", "fuse_expert": True},
    "bf16 int8": {"dtype": "bfloat16", "expert_weights": "int8"},
    "bf16 fused+int8": {"dtype": "bfloat16", "fuse_expert": True, "expert_weights": "int8"},
    "bf16 fused+int8 2 steps": {"dtype": "bfloat16", "fuse_expert": True, "expert_weights": "int8", "euler_steps": 2},
    "bf16 fused+int8 1 step": {"dtype": "bfloat16", "fuse_expert": True, "expert_weights": "int8", "euler_steps": 1},
    "bf16 slow dot_product": {"dtype": "bfloat16", "slow_attention": "dot_product"},
    "bf16 slow cudnn": {"dtype": "bfloat16", "slow_attention": "cudnn"},
    "bf16 slow fp8": {"dtype": "bfloat16", "slow_gemm": "fp8"},
    "bf16 slow cudnn + fp8": {"dtype": "bfloat16", "slow_attention": "cudnn", "slow_gemm": "fp8"},
    "bf16 slow fp8 static": {"dtype": "bfloat16", "slow_gemm": "fp8_static"},
    "bf16 slow cudnn + fp8 static": {"dtype": "bfloat16", "slow_attention": "cudnn", "slow_gemm": "fp8_static"},
    "bf16 slow fp8 bounded": {"dtype": "bfloat16", "slow_gemm": "fp8_bounded"},
    "bf16 slow cudnn + fp8 bounded": {"dtype": "bfloat16", "slow_attention": "cudnn", "slow_gemm": "fp8_bounded"},
}
REFERENCES = ("f32", "bf16")
# cuDNN's fused attention: no CPU kernel
GPU_ONLY = tuple(name for name, fields in OPTIONS.items() if fields.get("slow_attention") == "cudnn")
EXECUTED = 4  # chunk steps a closed-loop eval executes by default (train.main --exec-steps)


def option_actions(params: dict, cfg, batches: list[dict], keys: list, compute) -> "np.ndarray":
    """Actions `[N, H, A]` (f32, numpy) of `policy_apply` with `compute` on every batch (obs dicts with slow and fast
    fields) and its key; the params cast to the compute dtype and put in its serving form first."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from atvla_jax import policy
    from atvla_jax.serving_params import serving_params

    served = serving_params(policy.cast_params(params, jnp.dtype(compute.dtype)), compute)
    out = [policy.policy_apply(served, obs, key, cfg, compute=compute)[0] for obs, key in zip(batches, keys)]
    return np.concatenate([np.asarray(jax.device_get(a), np.float32) for a in out])


def errors(actions, reference) -> dict:
    """Max, mean and first-EXECUTED-steps mean of |actions - reference| (`[N, H, A]` each), and the reference's std."""
    import numpy as np

    err = np.abs(actions - reference)
    return {"max": float(err.max()), "mean": float(err.mean()), f"mean_first_{EXECUTED}": float(err[:, :EXECUTED].mean()),
            "reference_std": float(reference.std())}


def measure(params: dict, cfg, batches: list[dict], key, options: dict = OPTIONS, progress: bool = True,
            others: dict | None = None) -> dict:
    """The accuracy table of `options` (name -> Compute fields) on `batches`: {"rows": [{option, compute, errors vs
    each reference, seconds}], "n_obs"}. The references are computed first. `others` (name -> (params, Compute
    fields)) adds rows of other weights of the same config, e.g. a distilled few-step student, against the same
    references of `params`."""
    import jax

    from atvla_jax.config import Compute

    keys = list(jax.random.split(key, len(batches)))
    runs = {n: (params, options[n]) for n in REFERENCES if n in options}
    runs.update({n: (params, f) for n, f in options.items() if n not in REFERENCES})
    runs.update(others or {})
    acts, rows = {}, []
    for name, (weights, fields) in runs.items():
        t0 = time.perf_counter()
        compute = Compute(**fields)
        acts[name] = option_actions(weights, cfg, batches, keys, compute)
        row = {"option": name, "compute": dataclasses.asdict(compute), "seconds": time.perf_counter() - t0,
               "vs": {ref: errors(acts[name], acts[ref]) for ref in REFERENCES if ref in acts}}
        rows.append(row)
        if progress:
            print(f"[serving_accuracy] {name:26s} " + "  ".join(
                f"vs {r}: max {e['max']:.4f} mean {e['mean']:.5f}" for r, e in row["vs"].items())
                  + f"  ({row['seconds']:.1f} s)", flush=True)
    return {"n_obs": int(acts[next(iter(runs))].shape[0]), "rows": rows}


def format_table(result: dict) -> str:
    """The table `measure` returns, as text (errors in action std units)."""
    head = f"{'option':26s}" + "".join(f" {'max vs ' + r:>11s} {'mean vs ' + r:>12s} {'first4 vs ' + r:>13s}"
                                       for r in REFERENCES)
    lines = [head]
    for row in result["rows"]:
        cells = ""
        for r in REFERENCES:
            e = row["vs"].get(r)
            cells += (f" {e['max']:11.5f} {e['mean']:12.6f} {e[f'mean_first_{EXECUTED}']:13.6f}" if e
                      else f" {'-':>11s} {'-':>12s} {'-':>13s}")
        lines.append(f"{row['option']:26s}{cells}")
    return "\n".join(lines)


def random_batches(cfg, n_obs: int, batch: int, seed: int = 0) -> list[dict]:
    """`n_obs` random valid observations (`timing.random_obs`) in batches of `batch`."""
    import jax
    import jax.numpy as jnp

    from atvla_jax.bench.timing import random_obs

    return [jax.tree.map(jnp.asarray, random_obs(cfg, batch, seed + i)) for i in range(max(1, n_obs // batch))]


def write_report(result: dict, path: str, **context) -> dict:
    """Add the run's context (machine, JAX) to `result`, print the table and write JSON to `path`."""
    import jax

    result = {**context, "jax": jax.__version__, "device": str(jax.devices()[0].device_kind), "host": platform.node(),
              "cpu_count": os.cpu_count(), "load_average_1_5_15": list(os.getloadavg()),
              "units": "normalized actions = units of the action std", **result}
    print(f"\naction error per serving option, {result['n_obs']} observations, in units of the action std "
          f"(against the f32 and the bf16 reference, same noise)")
    print(format_table(result))
    with open(path, "w") as fh:
        json.dump(result, fh, indent=1)
    print(f"json: {path}")
    return result


def add_common_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--obs", type=int, default=256, help="observations (default: %(default)s)")
    p.add_argument("--batch", type=int, default=32, help="observations per call (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--options", nargs="+", default=None, choices=sorted(OPTIONS), metavar="NAME",
                   help=f"a subset of the options (default: all): {', '.join(OPTIONS)}")
    p.add_argument("--json", default=None)


def selected(names, platform: str = "cpu") -> dict:
    """The OPTIONS named (None: all that run on `platform`, "cpu" or "gpu"), with both references always. Naming a
    GPU-only option (`GPU_ONLY`) off the GPU is an error that says so."""
    off = [n for n in (names or ()) if n in GPU_ONLY and platform != "gpu"]
    if off:
        raise SystemExit(f"--options {' '.join(off)}: runs on a GPU only (this process runs on {platform})")
    if names:
        return {n: f for n, f in OPTIONS.items() if n in names or n in REFERENCES}
    return {n: f for n, f in OPTIONS.items() if platform == "gpu" or n not in GPU_ONLY}


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m atvla_jax.bench.serving_accuracy", description=__doc__.splitlines()[0])
    p.add_argument("--config", default="sim_small")
    p.add_argument("--variant", default="Ex3")
    p.add_argument("--device", default="cpu", choices=("cpu", "gpu"), help="where to run (default: %(default)s)")
    add_common_args(p)
    args = p.parse_args(argv)
    import jax

    jax.config.update("jax_platforms", {"cpu": "cpu", "gpu": "cuda"}[args.device])
    from atvla_jax import config, policy

    cfg = config.get(args.config, variant=args.variant, adaln_zero=False)
    params = policy.init(jax.random.key(args.seed), cfg)
    result = measure(params, cfg, random_batches(cfg, args.obs, args.batch, args.seed), jax.random.key(args.seed + 1),
                     selected(args.options, jax.default_backend()))
    write_report(result, args.json or f"serving_accuracy_{cfg.name}_random.json", model=f"random {cfg.name} "
                 f"{cfg.variant} (adaln_zero=False)", inputs="random observations (bench.timing.random_obs)")


if __name__ == "__main__":
    sys.exit(main())
