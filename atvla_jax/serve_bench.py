"""Serving benchmark (DESIGN §5): compile time, slow / fast / fused latency, peak memory, and the floors.

    python -m atvla_jax.serve_bench [--config sim_small|sim|go1] [--device cpu|gpu] [--dtype bf16|f32]
                                    [--steps N] [--batch B] [--iters N] [--json PATH] [--xla-flags "..."]
                                    [--unroll-steps] [--attention-impl einsum|xla|cudnn] [--expert-kernels xla|pallas]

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
import resource
import sys
import time

from atvla_jax.config import ATTENTION_IMPLS, EXPERT_KERNELS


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
    p.add_argument("--attention-impl", default="einsum", choices=ATTENTION_IMPLS,
                   help="the action expert's attention kernel (cudnn: GPU only)")
    p.add_argument("--expert-kernels", default="xla", choices=EXPERT_KERNELS,
                   help="the action expert's dense sub-layers: jnp ops or the fused Pallas kernels (GPU; on CPU "
                        "Pallas' interpreter runs them, for checking only)")
    return p.parse_args(argv)


def percentiles(timed):
    """Wall-time percentiles (ms) and the mean process CPU time per call (ms; on a shared CPU host, wall
    p50 well above it means the benchmark was descheduled by other load)."""
    import numpy as np

    times_s, cpu_s = timed
    ms = np.asarray(times_s) * 1e3
    return {"p50_ms": float(np.percentile(ms, 50)), "p90_ms": float(np.percentile(ms, 90)),
            "p99_ms": float(np.percentile(ms, 99)), "mean_ms": float(ms.mean()), "min_ms": float(ms.min()),
            "cpu_ms_per_call": cpu_s / len(times_s) * 1e3, "n": int(ms.size)}


def time_calls(fn, arg_sets, warmup, iters):
    """(wall times per call, total process CPU s) of `fn(*args)` with block_until_ready, cycling `arg_sets`."""
    import jax

    for i in range(warmup):
        jax.block_until_ready(fn(*arg_sets[i % len(arg_sets)]))
    times = []
    cpu0 = time.process_time()
    for i in range(iters):
        args = arg_sets[i % len(arg_sets)]
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return times, time.process_time() - cpu0


def measure_bandwidth(device_kind: str):
    """Read bandwidth (bytes/s) of a jitted full reduction over a large f32 array."""
    import jax
    import jax.numpy as jnp

    n = (1 << 28) if device_kind == "gpu" else (1 << 24)  # 1 GiB on GPU, 64 MiB on CPU
    x = jnp.ones((n,), jnp.float32)
    f = jax.jit(lambda x: jnp.sum(x))
    times, _ = time_calls(f, [(x,)], 3, 20)
    return 4 * n / sorted(times)[len(times) // 2]


def measure_matmul_rate(device_kind: str, dtype):
    """FLOP/s of a jitted square matmul chain in `dtype`."""
    import jax
    import jax.numpy as jnp

    n, reps = (8192, 8) if device_kind == "gpu" else (1024, 4)
    a = jnp.ones((n, n), dtype) * 0.001
    f = jax.jit(lambda a: jax.lax.fori_loop(0, reps, lambda i, x: (x @ a).astype(dtype), a))
    times, _ = time_calls(f, [(a,)], 2, 10)
    return 2 * n**3 * reps / sorted(times)[len(times) // 2]


def program_flops(jitted, *args, **kwargs):
    """FLOPs XLA counts for one call, from the HLO cost analysis of the lowered program (no compile)."""
    lowered = jitted.lower(*args, **kwargs)
    for analyse in (lambda: lowered.cost_analysis(), lambda: lowered.compile().cost_analysis()):
        try:  # cost analysis is best-effort across backends / JAX versions
            cost = analyse()
            if isinstance(cost, (list, tuple)):
                cost = cost[0]
            if cost and "flops" in cost:
                return float(cost["flops"])
        except Exception:
            pass
    return float("nan")


def tree_bytes(tree):
    import jax

    return sum(int(x.size) * x.dtype.itemsize for x in jax.tree.leaves(tree))


def peak_memory(device):
    stats = None
    try:
        stats = device.memory_stats()
    except Exception:
        pass
    if stats and "peak_bytes_in_use" in stats:
        return {"source": "device.memory_stats", "peak_bytes": int(stats["peak_bytes_in_use"]),
                "bytes_in_use": int(stats.get("bytes_in_use", 0))}
    return {"source": "ru_maxrss (host RSS)", "peak_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}


def random_obs(cfg, batch, seed):
    import numpy as np

    rng = np.random.default_rng(seed)
    s, v = cfg.image_size, cfg.vt_image_size
    shapes = {"force6d": (batch, 4, 6), "marker2d": (batch, 4, cfg.n_markers, 2), "vt_image": (batch, 4, v, v, 3)}
    instruction = rng.integers(1, cfg.vocab_size, (batch, cfg.max_text_tokens)).astype(np.int32)
    instruction[:, cfg.max_text_tokens // 2:] = 0
    return {
        "images": rng.random((batch, cfg.n_cameras, s, s, 3), np.float32),
        "instruction": instruction,
        "state": rng.standard_normal((batch, cfg.state_dim)).astype(np.float32),
        "tactile": {cfg.tactile_format: rng.random(shapes[cfg.tactile_format], np.float32)},
    }


def run(args):
    flags = os.environ.get("XLA_FLAGS", "")
    if args.xla_flags:
        os.environ["XLA_FLAGS"] = (flags + " " + args.xla_flags).strip()
    import jax

    jax.config.update("jax_platforms", "cuda" if args.device == "gpu" else "cpu")
    import jax.numpy as jnp

    from atvla_jax import config, observations, policy

    device = jax.devices()[0]
    dtype = {"bf16": "bfloat16", "f32": "float32"}[args.dtype]
    overrides = {"variant": args.variant, "dtype": dtype, "unroll_steps": args.unroll_steps,
                 "attention_impl": args.attention_impl, "expert_kernels": args.expert_kernels}
    if args.steps is not None:
        overrides["flow_steps"] = args.steps
    cfg = config.get(args.config, **overrides)
    print(f"[serve_bench] {cfg.name} {cfg.variant} on {device.platform}:{device.device_kind}, jax {jax.__version__}, "
          f"dtype {dtype}, batch {args.batch}, flow steps {cfg.flow_steps}", flush=True)

    t0 = time.perf_counter()
    params = policy.init(jax.random.key(0), cfg)
    params = jax.device_put(policy.cast_params(params, jnp.dtype(dtype)), device)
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
    scfg = policy.slow_config(cfg)  # the slow stream ignores the variant / sampler fields
    compile_s = {}
    t0 = time.perf_counter()
    caches = [jax.block_until_ready(policy.slow_stream_jit(params, slow_in[0], cfg=scfg))]
    compile_s["slow"] = time.perf_counter() - t0
    caches += [policy.slow_stream_jit(params, s, cfg=scfg) for s in slow_in[1:]]
    t0 = time.perf_counter()
    jax.block_until_ready(policy.fast_stream_jit(params, caches[0], fast_in[0], keys[0], cfg=cfg))
    compile_s["fast"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(policy.policy_apply_jit(params, slow_in[0], fast_in[0], keys[0], cfg=cfg))
    compile_s["fused"] = time.perf_counter() - t0
    print("[serve_bench] compile (first call) s: " + ", ".join(f"{k} {v:.2f}" for k, v in compile_s.items()),
          flush=True)

    slow_fn = lambda o: policy.slow_stream_jit(params, o, cfg=scfg)  # noqa: E731
    fast_fn = lambda c, o, k: policy.fast_stream_jit(params, c, o, k, cfg=cfg)  # noqa: E731
    fused_fn = lambda s, f, k: policy.policy_apply_jit(params, s, f, k, cfg=cfg)  # noqa: E731
    latency = {
        "slow": percentiles(time_calls(slow_fn, [(s,) for s in slow_in], args.warmup, args.iters)),
        "fast": percentiles(time_calls(fast_fn, list(zip(caches, fast_in, keys)), args.warmup, args.iters)),
        "fused": percentiles(time_calls(fused_fn, list(zip(slow_in, fast_in, keys)), args.warmup, args.iters)),
    }
    for k, v in latency.items():
        print(f"[serve_bench] {k:5s} p50 {v['p50_ms']:.3f} ms  p90 {v['p90_ms']:.3f}  p99 {v['p99_ms']:.3f}  "
              f"min {v['min_ms']:.3f}  cpu/call {v['cpu_ms_per_call']:.3f}", flush=True)
    memory = peak_memory(device)

    # floors from rates measured now, on this device
    bandwidth = measure_bandwidth(args.device)
    matmul_rate = measure_matmul_rate(args.device, jnp.dtype(dtype))
    fast_params = {k: v for k, v in params.items() if k not in ("slow", "cache_projection")}
    cache_bytes = tree_bytes(caches[0])
    bytes_read = {
        "slow": tree_bytes({"slow": params["slow"], "cache_projection": params["cache_projection"]}),
        "fast": cfg.flow_steps * (tree_bytes(fast_params) + cache_bytes),
    }
    bytes_read["fused"] = bytes_read["slow"] + bytes_read["fast"]
    # straight-line code, so XLA counts every step; jnp kernels, whose FLOPs XLA can count (not Pallas')
    unrolled = dataclasses.replace(cfg, unroll_steps=True, expert_kernels="xla")
    flops = {
        "slow": program_flops(policy.slow_stream_jit, params, slow_in[0], cfg=scfg),
        "fast": program_flops(policy.fast_stream_jit, params, caches[0], fast_in[0], keys[0], cfg=unrolled),
    }
    flops["fused"] = flops["slow"] + flops["fast"]
    floors = {k: {"bytes": bytes_read[k], "flops": flops[k], "bytes_floor_ms": bytes_read[k] / bandwidth * 1e3,
                  "flops_floor_ms": flops[k] / matmul_rate * 1e3} for k in latency}
    for f in floors.values():
        f["floor_ms"] = max(v for v in (f["bytes_floor_ms"], f["flops_floor_ms"]) if v == v)  # skip NaN

    result = {
        "config": cfg.name, "variant": cfg.variant, "device": f"{device.platform}:{device.device_kind}",
        "n_devices": jax.device_count(), "host": platform.node(), "cpu_count": os.cpu_count(),
        "load_average_1_5_15": list(os.getloadavg()),
        "jax": jax.__version__, "dtype": dtype, "batch": args.batch, "flow_steps": cfg.flow_steps,
        "unroll_steps": cfg.unroll_steps, "expert_kernels": cfg.expert_kernels, "xla_flags": os.environ.get("XLA_FLAGS", ""), "iters": args.iters,
        "param_counts": counts, "init_s": init_s, "compile_s": compile_s, "latency": latency,
        "peak_memory": memory, "measured": {"read_bandwidth_GBps": bandwidth / 1e9, "matmul_TFLOPs": matmul_rate / 1e12},
        "slow_cache_bytes": cache_bytes, "floors": floors, "config_fields": dataclasses.asdict(cfg),
    }
    path = args.json or f"serve_bench_{cfg.name}_{args.device}.json"
    with open(path, "w") as fh:
        json.dump(result, fh, indent=1)

    print()
    print(f"AT-VLA serve_bench: {cfg.name} ({cfg.variant}), {result['device']}, {dtype}, batch {args.batch}, "
          f"{cfg.flow_steps} flow steps, jax {jax.__version__}")
    print("params: " + ", ".join(f"{k} {v / 1e6:.1f}M" for k, v in counts.items()))
    print(f"measured: read bandwidth {bandwidth / 1e9:.1f} GB/s, matmul {matmul_rate / 1e12:.3f} TFLOP/s; "
          f"peak memory {memory['peak_bytes'] / 2**20:.0f} MiB ({memory['source']}); "
          f"host load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    print(f"{'stream':6s} {'compile s':>9s} {'p50 ms':>9s} {'p90 ms':>9s} {'p99 ms':>9s} {'min ms':>9s} "
          f"{'cpu ms':>9s} {'floor ms':>9s} {'(bytes)':>9s} {'(flops)':>9s}")
    for k in latency:
        lat, fl = latency[k], floors[k]
        print(f"{k:6s} {compile_s[k]:9.2f} {lat['p50_ms']:9.3f} {lat['p90_ms']:9.3f} {lat['p99_ms']:9.3f} "
              f"{lat['min_ms']:9.3f} {lat['cpu_ms_per_call']:9.3f} {fl['floor_ms']:9.3f} {fl['bytes_floor_ms']:9.3f} "
              f"{fl['flops_floor_ms']:9.3f}")
    print(f"json: {path}")
    return result


def main(argv=None):
    args = parse_args(argv)
    if args.iters < 100:
        print("[serve_bench] note: --iters < 100; DESIGN §5 asks for >= 100 calls", file=sys.stderr)
    run(args)


if __name__ == "__main__":
    main()
