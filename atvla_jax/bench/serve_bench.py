"""Serving benchmark: compile time, slow / fast / apply latency, peak memory, and the floors.

    python -m atvla_jax.serve_bench [--config sim_small|sim|go1] [--device cpu|gpu] [--dtype bf16|f32]
                                    [--steps N] [--batch B] [--iters N] [--json PATH] [--xla-flags "..."]
                                    [--unroll-steps] [--attention-impl einsum|dot_product|cudnn|pallas]
                                    [--expert-kernels jnp|pallas] [--fuse-expert] [--expert-weights float|int8]
                                    [--euler-steps N] [--cache-layout token_major|head_major]
                                    [--slow-attention einsum|dot_product|cudnn]
                                    [--slow-gemm native|fp8|fp8_static|fp8_bounded]

slow = `policy.slow_stream`, fast = `policy.fast_stream` on a cached SlowCache, apply = `policy.policy_apply`
(both streams in one program, the 1:1 path). The last nine flags are `config.Compute`'s fields
(`unroll_steps`, `expert_attention`, `expert_dense`, and the serving options of issue 16 `fuse_expert`,
`expert_weights`, `euler_steps`, `cache_layout`, `slow_attention`, `slow_gemm`; the params are put in their form once,
`serving_params`, after the bf16 cast);
values from before `Compute` (`xla`) are still read. `--steps` changes the model config's flow steps, `--euler-steps`
only the sampler's: the same program.

Latency: p50/p90/p99 over `--iters` (>= 100) calls after warm-up, each timed with `block_until_ready`;
fresh inputs per call (keys and states rotate through pre-placed device arrays, so nothing is copied
from the host inside the timed region). Floors, from figures measured in the same run:
bytes floor = bytes that must be read / measured memory bandwidth (slow: its weights once; fast: action
expert + encoders + SlowCache once per denoising step), FLOPs floor = XLA's FLOP count of the program /
measured matmul rate. The table is printed last; everything also goes to `--json`.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time

from atvla_jax.bench.timing import (measure_bandwidth, measure_matmul_rate, peak_memory, percentiles, program_dot_flops,
                                    program_flops, random_obs, time_calls, tree_bytes)
from atvla_jax.config import (CACHE_LAYOUTS, EXPERT_ATTENTIONS, EXPERT_DENSES, EXPERT_WEIGHTS, LEGACY_COMPUTE,
                              SLOW_ATTENTIONS, SLOW_GEMMS, Compute, legacy_compute_value)

MIN_ITERS = 100  # fewer timed calls make p99 a single sample


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m atvla_jax.serve_bench", description=__doc__.splitlines()[0])
    p.add_argument("--config", default="sim_small")
    p.add_argument("--variant", default="Ex3", help="ablation variant (paper Table 3); Ex3 = gated force6d")
    p.add_argument("--device", choices=("cpu", "gpu"), default="cpu")
    p.add_argument("--dtype", choices=("bf16", "f32"), default="f32")
    p.add_argument("--steps", type=int, default=None, help="flow (Euler) steps; default: the config's (5)")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--iters", type=int, default=200)
    p.add_argument("--warmup", type=int, default=20)
    p.add_argument("--json", default=None, help="write the results here (default: serve_bench_<config>_<device>.json)")
    p.add_argument("--xla-flags", default="", help="appended to XLA_FLAGS before the backend starts")
    p.add_argument("--unroll-steps", action="store_true", help="straight-line Euler steps instead of fori_loop")
    p.add_argument("--attention-impl", default="einsum", choices=_with_legacy("attention_impl", EXPERT_ATTENTIONS),
                   help="Compute.expert_attention, the action expert's attention (cudnn: GPU only; xla = dot_product)")
    p.add_argument("--expert-kernels", default="jnp", choices=_with_legacy("expert_kernels", EXPERT_DENSES),
                   help="Compute.expert_dense, the action expert's dense sub-layers: jnp ops or the Pallas kernels "
                        "(GPU; on CPU Pallas' interpreter runs them, for checking only; xla = jnp)")
    p.add_argument("--fuse-expert", action="store_true", help="Compute.fuse_expert: the fused expert (issue 16)")
    p.add_argument("--expert-weights", default="float", choices=EXPERT_WEIGHTS,
                   help="Compute.expert_weights: int8 = weight-only int8 expert blocks (issue 16)")
    p.add_argument("--euler-steps", type=int, default=0, help="Compute.euler_steps (0: the config's flow steps)")
    p.add_argument("--cache-layout", default="token_major", choices=CACHE_LAYOUTS,
                   help="Compute.cache_layout: head_major = the slow stream lays the SlowCache out as the einsum "
                        "attention reads it, once, instead of every fast-stream call (issue 16)")
    p.add_argument("--slow-attention", default="einsum", choices=SLOW_ATTENTIONS,
                   help="Compute.slow_attention: the slow stream's self-attention (cudnn: the fused kernel, GPU only; "
                        "issue 16)")
    p.add_argument("--slow-gemm", default="native", choices=SLOW_GEMMS,
                   help="Compute.slow_gemm: fp8 = the slow stream's blocks' dense layers as FP8 GEMMs (e4m3 weights "
                        "and activations, per-tensor scales: Hopper's FP8 tensor cores; issue 16); fp8_static = the "
                        "same, the LayerNorm-fed layers' activation scales static (from the norm's bound); "
                        "fp8_bounded = all four layers' activation scales static (from the bound the norms and "
                        "weights put on each input)")
    p.add_argument("--profile", type=int, default=0, metavar="N",
                   help="also trace N calls of the slow and of the fast stream with jax.profiler and summarise their "
                        "kernels (bench.trace_summary; 0: off)")
    return p.parse_args(argv)


def _with_legacy(old_field: str, values: tuple) -> tuple:
    """The choices of a compute flag: `values` and the names its values had before `config.Compute`."""
    return values + tuple(LEGACY_COMPUTE[old_field][1])


def compute_of(args):
    """The `config.Compute` the flags name."""
    return Compute(dtype={"bf16": "bfloat16", "f32": "float32"}[args.dtype], unroll_steps=args.unroll_steps,
                   expert_attention=legacy_compute_value("attention_impl", args.attention_impl),
                   expert_dense=legacy_compute_value("expert_kernels", args.expert_kernels),
                   fuse_expert=args.fuse_expert, expert_weights=args.expert_weights, euler_steps=args.euler_steps,
                   cache_layout=args.cache_layout, slow_attention=args.slow_attention, slow_gemm=args.slow_gemm)


def run(args):
    flags = os.environ.get("XLA_FLAGS", "")
    if args.xla_flags:
        os.environ["XLA_FLAGS"] = (flags + " " + args.xla_flags).strip()
    import jax

    jax.config.update("jax_platforms", "cuda" if args.device == "gpu" else "cpu")
    import jax.numpy as jnp

    from atvla_jax import config, observations, policy
    from atvla_jax.flow_matching import sampler_steps
    from atvla_jax.serving_params import serving_params

    device = jax.devices()[0]
    compute = compute_of(args)
    dtype = compute.dtype
    overrides = {"variant": args.variant}
    if args.steps is not None:
        overrides["flow_steps"] = args.steps
    cfg = config.get(args.config, **overrides)
    steps = sampler_steps(cfg, compute)
    print(f"[serve_bench] {cfg.name} {cfg.variant} on {device.platform}:{device.device_kind}, jax {jax.__version__}, "
          f"dtype {dtype}, batch {args.batch}, flow steps {steps}, compute {compute}", flush=True)

    t0 = time.perf_counter()
    params = policy.init(jax.random.key(0), cfg)
    params = jax.device_put(policy.cast_params(params, jnp.dtype(dtype)), device)
    params = serving_params(params, compute)  # the fused / int8 / fp8 form, once (the checkpoint's params otherwise)
    jax.block_until_ready(params)
    init_s = time.perf_counter() - t0
    counts = policy.param_counts(params)
    print("[serve_bench] params: " + ", ".join(f"{k} {v / 1e6:.1f}M" for k, v in counts.items()), flush=True)

    n_sets = 4
    obs_sets = [jax.device_put(random_obs(cfg, args.batch, s), device) for s in range(n_sets)]
    keys = list(jax.random.split(jax.random.key(1), n_sets))
    slow_in = [observations.select_slow(o) for o in obs_sets]
    fast_in = [observations.select_fast(o, cfg) for o in obs_sets]

    # compile (first call = trace + compile + run), then the caches each call of the fast stream reads
    slow_fn = lambda o: policy.slow_stream_jit(params, o, cfg=cfg, compute=compute)  # noqa: E731
    # the fast stream gets the params it reads (`observations.fast_parts`), as a deployment's fast loop would: handing
    # it the slow stream's ~500 leaves too costs ~0.7 ms of host time per call on go1 (2026-12-21, H200)
    fast_params = {k: params[k] for k in observations.fast_parts(cfg)}
    fast_fn = lambda c, o, k: policy.fast_stream_jit(fast_params, c, o, k, cfg=cfg, compute=compute)  # noqa: E731
    apply_fn = lambda s, f, k: policy.policy_apply_jit(params, s, f, k, cfg=cfg, compute=compute)  # noqa: E731
    compile_s = {}
    t0 = time.perf_counter()
    caches = [jax.block_until_ready(slow_fn(slow_in[0]))]
    compile_s["slow"] = time.perf_counter() - t0
    caches += [slow_fn(s) for s in slow_in[1:]]
    t0 = time.perf_counter()
    jax.block_until_ready(fast_fn(caches[0], fast_in[0], keys[0]))
    compile_s["fast"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(apply_fn(slow_in[0], fast_in[0], keys[0]))
    compile_s["apply"] = time.perf_counter() - t0
    print("[serve_bench] compile (first call) s: " + ", ".join(f"{k} {v:.2f}" for k, v in compile_s.items()),
          flush=True)

    latency = {
        "slow": percentiles(time_calls(slow_fn, [(s,) for s in slow_in], args.warmup, args.iters)),
        "fast": percentiles(time_calls(fast_fn, list(zip(caches, fast_in, keys)), args.warmup, args.iters)),
        "apply": percentiles(time_calls(apply_fn, list(zip(slow_in, fast_in, keys)), args.warmup, args.iters)),
    }
    for k, v in latency.items():
        print(f"[serve_bench] {k:5s} p50 {v['p50_ms']:.3f} ms  p90 {v['p90_ms']:.3f}  p99 {v['p99_ms']:.3f}  "
              f"min {v['min_ms']:.3f}  cpu/call {v['cpu_ms_per_call']:.3f}", flush=True)
    memory = peak_memory(device)
    profile = {}
    if args.profile:  # where each stream's device time goes (kernels per call, busy time, the top kernels)
        from atvla_jax.bench.trace_summary import format_summary, profile_calls
        profile = {"slow": profile_calls(slow_fn, [(s,) for s in slow_in], args.profile),
                   "fast": profile_calls(fast_fn, list(zip(caches, fast_in, keys)), args.profile)}
        for k, v in profile.items():
            print(f"[serve_bench] {k} profile:\n" + (format_summary(v) if "error" not in v else f"  error: {v['error']}"),
                  flush=True)

    # floors from rates measured now, on this device
    bandwidth = measure_bandwidth(args.device)
    matmul_rate = measure_matmul_rate(args.device, jnp.dtype(dtype))
    cache_bytes = tree_bytes(caches[0])
    bytes_read = {
        "slow": tree_bytes({"slow": params["slow"], "cache_projection": params["cache_projection"]}),
        "fast": steps * (tree_bytes(fast_params) + cache_bytes),
    }
    bytes_read["apply"] = bytes_read["slow"] + bytes_read["fast"]
    # straight-line code, so XLA counts every step; jnp ops, whose FLOPs XLA can count (not Pallas')
    unrolled = dataclasses.replace(compute, unroll_steps=True, expert_dense="jnp")
    programs = {"slow": (policy.slow_stream_jit, (params, slow_in[0]), compute),
                "fast": (policy.fast_stream_jit, (params, caches[0], fast_in[0], keys[0]), unrolled)}
    # the floors count matmul FLOPs on the lowered program (XLA:GPU's cost analysis gave go1's slow stream 0.41 of its
    # 3.12 TFLOP on JAX 0.11.2, timing.dot_flops); XLA's own count is kept beside it
    flops = {k: program_dot_flops(f, *a, cfg=cfg, compute=c) for k, (f, a, c) in programs.items()}
    xla_flops = {k: program_flops(f, *a, cfg=cfg, compute=c) for k, (f, a, c) in programs.items()}
    flops["apply"], xla_flops["apply"] = flops["slow"] + flops["fast"], xla_flops["slow"] + xla_flops["fast"]
    floors = {k: {"bytes": bytes_read[k], "flops": flops[k], "xla_flops": xla_flops[k],
                  "bytes_floor_ms": bytes_read[k] / bandwidth * 1e3, "flops_floor_ms": flops[k] / matmul_rate * 1e3}
              for k in latency}
    for k, f in floors.items():
        f["floor_ms"] = max(v for v in (f["bytes_floor_ms"], f["flops_floor_ms"]) if v == v)  # skip NaN
        f["bytes_floor_fraction"] = f["bytes_floor_ms"] / latency[k]["p50_ms"]  # of the bytes floor, reached at p50

    result = {
        "config": cfg.name, "variant": cfg.variant, "device": f"{device.platform}:{device.device_kind}",
        "n_devices": jax.device_count(), "host": platform.node(), "cpu_count": os.cpu_count(),
        "load_average_1_5_15": list(os.getloadavg()),
        "jax": jax.__version__, "dtype": dtype, "batch": args.batch, "flow_steps": steps,
        "compute": dataclasses.asdict(compute), "xla_flags": os.environ.get("XLA_FLAGS", ""), "iters": args.iters,
        "param_counts": counts, "init_s": init_s, "compile_s": compile_s, "latency": latency,
        "peak_memory": memory, "measured": {"read_bandwidth_GBps": bandwidth / 1e9, "matmul_TFLOPs": matmul_rate / 1e12},
        "slow_cache_bytes": cache_bytes, "floors": floors, "config_fields": dataclasses.asdict(cfg),
        **({"profile": profile} if profile else {}),
    }
    path = args.json or f"serve_bench_{cfg.name}_{args.device}.json"
    with open(path, "w") as fh:
        json.dump(result, fh, indent=1)

    print()
    print(f"AT-VLA serve_bench: {cfg.name} ({cfg.variant}), {result['device']}, {dtype}, batch {args.batch}, "
          f"{steps} flow steps, jax {jax.__version__}")
    print("params: " + ", ".join(f"{k} {v / 1e6:.1f}M" for k, v in counts.items()))
    print(f"measured: read bandwidth {bandwidth / 1e9:.1f} GB/s, matmul {matmul_rate / 1e12:.3f} TFLOP/s; "
          f"peak memory {memory['peak_bytes'] / 2**20:.0f} MiB ({memory['source']}); "
          f"host load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    print(f"{'stream':6s} {'compile s':>9s} {'p50 ms':>9s} {'p90 ms':>9s} {'p99 ms':>9s} {'min ms':>9s} "
          f"{'cpu ms':>9s} {'floor ms':>9s} {'(bytes)':>9s} {'(flops)':>9s} {'bytes/p50':>9s}")
    for k in latency:
        lat, fl = latency[k], floors[k]
        print(f"{k:6s} {compile_s[k]:9.2f} {lat['p50_ms']:9.3f} {lat['p90_ms']:9.3f} {lat['p99_ms']:9.3f} "
              f"{lat['min_ms']:9.3f} {lat['cpu_ms_per_call']:9.3f} {fl['floor_ms']:9.3f} {fl['bytes_floor_ms']:9.3f} "
              f"{fl['flops_floor_ms']:9.3f} {fl['bytes_floor_fraction']:9.0%}")
    print(f"json: {path}")
    return result


def main(argv=None):
    args = parse_args(argv)
    if args.iters < MIN_ITERS:
        print(f"[serve_bench] note: --iters < {MIN_ITERS}: p99 is then one or two samples", file=sys.stderr)
    run(args)


if __name__ == "__main__":
    main()
