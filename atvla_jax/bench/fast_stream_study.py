"""Where the fast stream's time goes: timed variants of one config's `fast_stream`, in one process.

    python -m atvla_jax.bench.fast_stream_study [--config go1] [--device gpu] [--dtype bf16] [--iters 100] [--json PATH]

Every variant compiles the same `policy.fast_stream_jit` with another `config.Compute`, a smaller model or XLA
options and is timed like serve_bench (p50 over `--iters` calls after warm-up, `block_until_ready`, rotating
inputs):

- the Euler loop as `fori_loop` or unrolled (`unroll_steps`);
- the expert's attention as our einsum or one `jax.nn.dot_product_attention` call (`expert_attention`
  "dot_product", or "cudnn" on GPU);
- on GPU, the expert's dense sub-layers as the Pallas kernels of `kernels.dense` (`expert_dense="pallas"`)
  and its attention as the Pallas kernel of `kernels.attention` (`expert_attention="pallas"`);
- XLA:GPU command buffers (CUDA graphs) also over while loops and conditionals, and for graphs of any size;
  with them, GEMMs by cuBLAS instead of XLA's Triton emitter (M = 1 + H rows is a skinny GEMM);
- 1 flow step and half the expert layers, so the per-step and per-layer costs can be read off.

The SlowCache is random with the config's shape (the slow stream is not part of this study). For each
variant the kernel launches per call are counted from the optimized HLO (fusions, library calls and copies;
a while body counts once per trip). With `--profile N` each variant's N calls are also traced with
`jax.profiler` and summarised (`bench.trace_summary`: kernels per call, device busy time, the kinds of kernel).
Prints a table; writes JSON.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import sys
import time

COMMAND_BUFFER_ALL = "FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
LAUNCH_OPS = ("fusion", "custom-call", "copy", "copy-start", "dynamic-update-slice", "dynamic-slice", "gather",
              "scatter", "sort", "reduce", "convolution", "dot", "transpose", "broadcast", "iota", "concatenate")


def count_launches(hlo_text: str) -> int:
    """Kernel launches per call of an optimized HLO module (approximate: one per fusion / library call /
    unfused op in the entry computation and in while bodies, times the loop's known trip count)."""
    comps, name, body = {}, None, []
    for line in hlo_text.splitlines():
        m = re.match(r"^(ENTRY )?%?([\w.\-]+) .*\{\s*$", line)
        if m and not line.startswith(" "):
            name, body = ("ENTRY" if m.group(1) else m.group(2)), []
            continue
        if line.startswith("}"):
            if name is not None:
                comps[name] = body
            name = None
            continue
        if name is not None:
            body.append(line)

    def op(line):
        m = re.search(r"=.*?\b([a-z][\w\-]*)\(", line)
        return m.group(1) if m else None

    def launches(comp: str, seen=()) -> int:
        if comp not in comps or comp in seen:
            return 0
        total = 0
        for line in comps[comp]:
            o = op(line)
            if o in LAUNCH_OPS:
                total += 1
            elif o == "while":
                trips = re.search(r'"known_trip_count":\{"n":"(\d+)"', line)
                n = int(trips.group(1)) if trips else 1
                b = re.search(r"body=%?([\w.\-]+)", line)
                c = re.search(r"condition=%?([\w.\-]+)", line)
                total += n * launches(b.group(1), seen + (comp,)) + (n + 1) * launches(c.group(1), seen + (comp,))
            elif o in ("call", "conditional"):
                for callee in re.findall(r"(?:to_apply|calls|branch_computations=\{)[=%]*([\w.\-]+)", line):
                    total += launches(callee, seen + (comp,))
        return total

    return launches("ENTRY")


def variants(device: str, cfg):
    """(name, overrides of `config.Compute` or of the model config, XLA compiler options) of every timed variant
    on this device."""
    out = [("baseline: fori_loop, einsum attention", {}, {})]
    if device == "gpu":  # most informative first: a time box that cuts the study short keeps these
        graphs = {"xla_gpu_enable_command_buffer": COMMAND_BUFFER_ALL, "xla_gpu_graph_min_graph_size": 1}
        pallas = {"unroll_steps": True, "expert_dense": "pallas"}
        all_pallas = {**pallas, "expert_attention": "pallas"}
        out += [
            ("unrolled + CUDA graphs", {"unroll_steps": True}, graphs),
            ("unrolled + Pallas dense + Pallas attention", all_pallas, {}),
            ("unrolled + Pallas dense + Pallas attn + graphs", all_pallas, graphs),
            ("unrolled + Pallas dense + cuDNN + graphs", {**pallas, "expert_attention": "cudnn"}, graphs),
            ("unrolled Euler steps", {"unroll_steps": True}, {}),
            ("fori_loop + CUDA graphs incl. while", {}, graphs),
            ("unrolled + Pallas dense", pallas, {}),
            ("unrolled + CUDA graphs, cuBLAS GEMMs", {"unroll_steps": True},
             {**graphs, "xla_gpu_enable_triton_gemm": False}),
            ("unrolled + cuDNN attention", {"unroll_steps": True, "expert_attention": "cudnn"}, {}),
            ("unrolled + cuDNN + CUDA graphs", {"unroll_steps": True, "expert_attention": "cudnn"}, graphs),
        ]
    else:
        out += [("unrolled Euler steps", {"unroll_steps": True}, {}),
                ("unrolled + dot_product attention", {"unroll_steps": True, "expert_attention": "dot_product"}, {})]
    out += [("1 flow step (unrolled)", {"unroll_steps": True, "flow_steps": 1}, {}),
            (f"{cfg.expert_layers // 2} expert layers (unrolled)",
             {"unroll_steps": True, "expert_layers": cfg.expert_layers // 2}, {})]
    return out


def serving_variants(device: str, cfg):
    """The serving options of issue 16 (`--variants serving`): on the fastest serve_bench settings of the profile of
    2026-12-15 (fori_loop, CUDA graphs incl. while loops, on GPU), the fused expert, int8 weights, both, fewer Euler
    steps on the best of them, and the cuDNN attention (full-shape mask, first run on a GPU)."""
    graphs = {"xla_gpu_enable_command_buffer": COMMAND_BUFFER_ALL, "xla_gpu_graph_min_graph_size": 1} \
        if device == "gpu" else {}
    fused, int8 = {"fuse_expert": True}, {"expert_weights": "int8"}
    both = {**fused, **int8}
    attention = "cudnn" if device == "gpu" else "dot_product"
    # most wanted first (a time box that cuts the study short keeps these): the reference, 1 and 2 Euler steps (the
    # distilled students' cost, train.distill), the cache in the layout the attention reads (no per-call transpose:
    # ~0.16 ms of a 1-step call on an H200, 2026-12-21), then fused + int8 (slower than the reference at 5 steps on an H100,
    # 2026-12-21: docs/performance.md); unrolled programs compile slowest
    head_major = {"cache_layout": "head_major"}
    return [("baseline (fori + graphs)" if graphs else "baseline (fori)", {}, graphs),
            ("1 Euler step", {"euler_steps": 1}, graphs),
            ("1 Euler step, head-major cache", {"euler_steps": 1, **head_major}, graphs),
            ("head-major cache", head_major, graphs),
            ("2 Euler steps", {"euler_steps": 2}, graphs),
            ("fused + int8", both, graphs),
            ("fused + int8, 1 Euler step", {**both, "euler_steps": 1}, graphs),
            ("fused + int8, 2 Euler steps", {**both, "euler_steps": 2}, graphs),
            ("fused", fused, graphs),
            ("int8", int8, graphs),
            (f"{attention} attention", {"expert_attention": attention}, graphs),
            (f"fused + int8 + {attention} attention", {**both, "expert_attention": attention}, graphs),
            ("fused + int8, unrolled", {**both, "unroll_steps": True}, graphs),
            (f"{attention} attention, unrolled, no graphs", {"expert_attention": attention, "unroll_steps": True}, {})]


VARIANT_SETS = {"study": variants, "serving": serving_variants}


def split_overrides(overrides: dict) -> tuple[dict, dict]:
    """A variant's overrides -> (the model config's, `config.Compute`'s)."""
    from atvla_jax.config import Compute
    compute = {f.name for f in dataclasses.fields(Compute)}
    return ({k: v for k, v in overrides.items() if k not in compute},
            {k: v for k, v in overrides.items() if k in compute})


def serve_bench_args(overrides: dict, options: dict) -> list[str] | None:
    """The `serve_bench` arguments that run a variant's settings (None when it changes the model's shape)."""
    model, compute = split_overrides(overrides)
    if model or "dtype" in compute:
        return None
    out = ["--unroll-steps"] if compute.get("unroll_steps") else []
    if "expert_attention" in compute:
        out += ["--attention-impl", compute["expert_attention"]]
    if "expert_dense" in compute:
        out += ["--expert-kernels", compute["expert_dense"]]
    if compute.get("fuse_expert"):
        out += ["--fuse-expert"]
    if "expert_weights" in compute:
        out += ["--expert-weights", compute["expert_weights"]]
    if compute.get("euler_steps"):
        out += ["--euler-steps", str(compute["euler_steps"])]
    if "cache_layout" in compute:
        out += ["--cache-layout", compute["cache_layout"]]
    if options:
        flag = lambda v: str(v).lower() if isinstance(v, bool) else v  # noqa: E731  (XLA_FLAGS spells true/false)
        out += ["--xla-flags", " ".join(f"--{k}={flag(v)}" for k, v in options.items())]
    return out


def best_serve_bench_args(result: dict) -> list[str]:
    """The serve_bench arguments of the fastest same-shape variant in a study result."""
    rows = [r for r in result["rows"] if "p50_ms" in r and r.get("serve_bench_args") is not None]
    return min(rows, key=lambda r: r["p50_ms"])["serve_bench_args"] if rows else []


def run(args):
    if args.xla_flags:
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + args.xla_flags).strip()
    import jax
    jax.config.update("jax_platforms", "cuda" if args.device == "gpu" else "cpu")
    import jax.numpy as jnp
    import numpy as np

    from atvla_jax import config, observations, policy
    from atvla_jax.bench.timing import measure_bandwidth, peak_memory, percentiles, random_obs, time_calls, tree_bytes
    from atvla_jax.bench import trace_summary
    from atvla_jax.bench.trace_summary import format_summary
    from atvla_jax.flow_matching import sampler_steps
    from atvla_jax.serving_params import serving_params
    from atvla_jax.slow_cache import SlowCache, to_layout

    device = jax.devices()[0]
    dtype = {"bf16": "bfloat16", "f32": "float32"}[args.dtype]
    cfg = config.get(args.config, variant=args.variant)
    compute = config.Compute(dtype=dtype)
    every = VARIANT_SETS[args.variants](args.device, cfg)
    variants = [v for v in every if not args.only or v[0] in args.only]
    if args.only and len(variants) != len(args.only):
        raise SystemExit(f"--only {args.only}: not all are variants of {args.variants!r}, which are "
                         f"{[v[0] for v in every]}")
    print(f"[fast_stream_study] {cfg.name} {cfg.variant} on {device.platform}:{device.device_kind}, "
          f"jax {jax.__version__}, {dtype}, batch {args.batch}", flush=True)
    # Only the fast-stream parts are used: a 1-layer slow stream keeps the host-side init short.
    small_slow = dataclasses.replace(cfg, slow_layers=1, vit_layers=0, vocab_size=8)
    params = policy.init(jax.random.key(0), small_slow)
    params = {k: v for k, v in params.items() if k not in ("slow", "cache_projection")}
    params = jax.device_put(policy.cast_params(params, jnp.dtype(dtype)), device)
    rng = np.random.default_rng(0)
    shape = (cfg.expert_layers, args.batch, cfg.n_slow_tokens, cfg.expert_kv_heads, cfg.expert_head_dim)
    caches = [SlowCache(keys=jnp.asarray(rng.standard_normal(shape), dtype),
                        values=jnp.asarray(rng.standard_normal(shape), dtype),
                        mask=jnp.asarray(np.arange(cfg.n_slow_tokens) < cfg.n_slow_tokens - 4)[None].repeat(args.batch, 0))
              for _ in range(2)]
    fast_in = [observations.select_fast(jax.device_put(random_obs(cfg, args.batch, s), device), cfg) for s in range(2)]
    keys = list(jax.random.split(jax.random.key(1), 2))
    print(f"[fast_stream_study] action expert {sum(x.size for x in jax.tree.leaves(params['expert'])) / 1e6:.0f}M "
          f"params, SlowCache {tree_bytes(caches[0]) / 2**20:.0f} MiB", flush=True)

    path = args.json or f"fast_stream_study_{cfg.name}_{args.device}.json"
    result = {"config": cfg.name, "variant": cfg.variant, "device": f"{device.platform}:{device.device_kind}",
              "jax": jax.__version__, "dtype": dtype, "batch": args.batch, "flow_steps": cfg.flow_steps,
              "expert_layers": cfg.expert_layers, "iters": args.iters, "xla_flags": os.environ.get("XLA_FLAGS", ""),
              "complete": False, "rows": []}
    rows = result["rows"]
    for name, overrides, options in variants:
        model_over, compute_over = split_overrides(overrides)
        vcfg, vcompute = dataclasses.replace(cfg, **model_over), dataclasses.replace(compute, **compute_over)
        p = params
        if vcfg.expert_layers != cfg.expert_layers:
            p = {**params, "expert": {**params["expert"], "blocks": params["expert"]["blocks"][:vcfg.expert_layers]}}
        p = serving_params(p, vcompute)  # the fused / int8 form where the variant reads one
        cs = [to_layout(c._replace(keys=c.keys[:vcfg.expert_layers], values=c.values[:vcfg.expert_layers]),
                        vcompute.cache_layout) for c in caches]  # head-major: as the slow stream would hand it over
        row = {"variant": name, "overrides": overrides, "compiler_options": options,
               "serve_bench_args": serve_bench_args(overrides, options), "euler_steps": sampler_steps(vcfg, vcompute),
               "bytes_per_step": tree_bytes(p) + tree_bytes(cs[0])}  # what each Euler step must read
        try:
            t0 = time.perf_counter()
            compiled = policy.fast_stream_jit.lower(p, cs[0], fast_in[0], keys[0], cfg=vcfg, compute=vcompute).compile(
                compiler_options=options or None)
            row["compile_s"] = time.perf_counter() - t0
            if args.hlo_dir:  # the optimized program, to read what a kernel of the profile is
                write_hlo(args.hlo_dir, name, compiled.as_text())
            try:
                row["launches"] = count_launches(compiled.as_text())
            except Exception as e:  # the HLO text is best-effort
                row["launches_error"] = repr(e)
            sets = [(p, c, f, k) for c, f, k in zip(cs, fast_in, keys)]
            row.update(percentiles(time_calls(compiled, sets, args.warmup, args.iters)))
            if args.profile:
                row["profile"] = trace_summary.profile_calls(compiled, sets, args.profile)
        except Exception as e:  # a variant this backend can't build is reported, not fatal
            row["error"] = f"{type(e).__name__}: {str(e).splitlines()[0][:300]}"
        rows.append(row)
        if "error" in row:
            print(f"  {name:44s} ERROR {row['error']}", flush=True)
        else:
            print(f"  {name:44s} p50 {row['p50_ms']:8.3f} ms  p90 {row['p90_ms']:8.3f}  min {row['min_ms']:8.3f}  "
                  f"launches {row.get('launches', '?')}  compile {row['compile_s']:.1f} s", flush=True)
            if "profile" in row:
                print(format_summary(row["profile"]) if "error" not in row["profile"]
                      else f"  profile error: {row['profile']['error']}", flush=True)
        _write(path, result)  # each finished variant is kept, even if a time box stops the study later

    # the bytes floor: every step reads the fast-stream weights and the SlowCache once
    bandwidth = measure_bandwidth(args.device)
    step_bytes = tree_bytes(params) + tree_bytes(caches[0])
    floor_ms = cfg.flow_steps * step_bytes / bandwidth * 1e3
    memory = peak_memory(device)
    print(f"[fast_stream_study] read bandwidth {bandwidth / 1e9:.0f} GB/s; {cfg.flow_steps} steps x "
          f"{step_bytes / 2**20:.0f} MiB -> bytes floor {floor_ms:.3f} ms; peak memory {memory['peak_bytes'] / 2**20:.0f} MiB",
          flush=True)
    for r in rows:  # each variant's own bytes floor (int8 reads fewer bytes, fewer steps read them fewer times)
        r["bytes_floor_ms"] = r["euler_steps"] * r["bytes_per_step"] / bandwidth * 1e3
        if "p50_ms" in r:
            r["bytes_floor_fraction"] = r["bytes_floor_ms"] / r["p50_ms"]
    result.update(complete=True, load_average_1_5_15=list(os.getloadavg()), read_bandwidth_GBps=bandwidth / 1e9,
                  bytes_per_step=step_bytes, bytes_floor_ms=floor_ms, peak_memory=memory,
                  best_serve_bench_args=best_serve_bench_args(result))
    _write(path, result)
    print(f"\nfast stream variants: {cfg.name}, {result['device']}, {dtype}, batch {args.batch}")
    print(f"{'variant':44s} {'p50 ms':>8s} {'p90 ms':>8s} {'launches':>9s} {'compile s':>9s} {'floor ms':>8s} "
          f"{'floor/p50':>9s}")
    for r in rows:
        if "error" in r:
            print(f"{r['variant']:44s} {'error':>8s}")
        else:
            print(f"{r['variant']:44s} {r['p50_ms']:8.3f} {r['p90_ms']:8.3f} {r.get('launches', -1):9d} "
                  f"{r['compile_s']:9.1f} {r['bytes_floor_ms']:8.3f} {r['bytes_floor_fraction']:9.0%}")
    print(f"bytes floor ({cfg.flow_steps} steps): {floor_ms:.3f} ms at {bandwidth / 1e9:.0f} GB/s")
    print(f"json: {path}")
    return result


def write_hlo(folder: str, variant: str, text: str) -> str:
    """Write a variant's optimized HLO as `folder/<variant as a file name>.hlo.txt.gz`; returns the path."""
    import gzip
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, re.sub(r"[^\w]+", "_", variant).strip("_") + ".hlo.txt.gz")
    with gzip.open(path, "wt") as fh:
        fh.write(text)
    return path


def _write(path: str, result: dict):
    with open(path, "w") as fh:
        json.dump(result, fh, indent=1)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m atvla_jax.bench.fast_stream_study", description=__doc__.splitlines()[0])
    p.add_argument("--config", default="go1")
    p.add_argument("--variant", default="Ex3")
    p.add_argument("--device", choices=("cpu", "gpu"), default="gpu")
    p.add_argument("--dtype", choices=("bf16", "f32"), default="bf16")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--iters", type=int, default=100)
    p.add_argument("--warmup", type=int, default=10)
    p.add_argument("--profile", type=int, default=0, metavar="N",
                   help="also trace N calls of each variant with jax.profiler and summarise its kernels (0: off)")
    p.add_argument("--xla-flags", default="", help="appended to XLA_FLAGS before the backend starts")
    p.add_argument("--variants", default="study", choices=sorted(VARIANT_SETS),
                   help="study: where the time goes (default); serving: the serving options of issue 16")
    p.add_argument("--only", nargs="+", default=None, metavar="VARIANT",
                   help="run only these variants of the set (their names as the table prints them)")
    p.add_argument("--hlo-dir", default=None, help="write each variant's optimized HLO there (gzipped text)")
    p.add_argument("--json", default=None)
    run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
