"""The fast stream's Pallas kernels alone, at one config's shapes, over their block sizes, against XLA.

    python -m atvla_jax.bench.kernel_bench [--config go1] [--device gpu] [--dtype bf16] [--calls 20] [--json PATH]

A DiT block at serving batch has five distinct dense shapes (S = the expert's tokens padded to a power of
2): the modulated q/k/v, the modulated cross-attention query, the residual attention output (self and
cross share it), the modulated fc1 + GELU and the residual fc2; and two attention shapes (self over the S
tokens, cross over the padded SlowCache). For each shape and each block size that Triton's rules allow,
the kernel is checked against its jnp definition (max abs error, f32 reference) and timed:

- GPU: device time per call, from one `jax.profiler` trace of all candidates (each kernel's name carries
  its shape and blocks, `kernels.dense.kernel_name`), and separately the jnp definition compiled by XLA
  (device busy time of its kernels per call, one trace per shape);
- CPU: wall p50 per call. Pallas runs in its interpreter there: a smoke test of this tool, not a speed.

Dense rows also give the weight-read bandwidth (bytes of w / device time): at batch 1 these layers are
bandwidth-bound, so GB/s against the card's copy rate says how far each tiling is from its floor, and the
fastest tiling per shape is what `kernels.dense`'s defaults should be. Prints a table per shape; writes JSON.
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import json

BLOCK_N = (16, 32, 64)
BLOCK_K = (128, 256, 512)
BLOCK_T = (32, 64, 128, 256)


@dataclasses.dataclass(frozen=True)
class Shape:
    """One kernel call of a DiT block: `kind` "modulated" | "modulated_gelu" | "residual" | "attention";
    dense: S x K -> N; attention: S queries x `heads` over T keys of `kv_heads` x `head_dim`."""
    name: str
    kind: str
    s: int
    k: int = 0
    n: int = 0
    t: int = 0
    heads: int = 0
    kv_heads: int = 0
    head_dim: int = 0


def block_shapes(cfg) -> list[Shape]:
    """The distinct kernel shapes of one DiT block of `cfg` at batch 1."""
    from atvla_jax.kernels.dense import pow2_block
    s, d, dh = pow2_block(1 + cfg.chunk), cfg.expert_width, cfg.expert_head_dim
    hq, hkv = cfg.expert_heads, cfg.expert_kv_heads
    mlp = int(d * cfg.expert_mlp_ratio)
    heads = dict(heads=hq, kv_heads=hkv, head_dim=dh)
    return [
        Shape("self q/k/v", "modulated", s, d, (hq + 2 * hkv) * dh),
        Shape("cross q", "modulated", s, d, hq * dh),
        Shape("attn out (self, cross)", "residual", s, hq * dh, d),
        Shape("mlp fc1 + gelu", "modulated_gelu", s, d, mlp),
        Shape("mlp fc2", "residual", s, mlp, d),
        Shape("self attention", "attention", s, t=s, **heads),
        Shape("cross attention", "attention", s, t=cfg.n_slow_tokens, **heads),
    ]


def candidates(shape: Shape) -> list[dict]:
    """The block sizes to try for `shape` (those Triton's power-of-2 rule allows)."""
    from atvla_jax.kernels.dense import pow2_block
    if shape.kind == "attention":
        return [{"block_t": t} for t in BLOCK_T if t <= pow2_block(shape.t)]
    return [{"block_n": n, "block_k": k} for n, k in itertools.product(BLOCK_N, BLOCK_K)
            if n <= shape.n and k <= shape.k and shape.n % n == 0 and shape.k % k == 0]


def make_inputs(shape: Shape, dtype, seed: int = 0) -> dict:
    """Random inputs of `shape` (numpy f32, cast to `dtype` by the caller's device_put)."""
    import numpy as np
    rng = np.random.default_rng(seed)
    r = lambda *dims, scale=1.0: (rng.standard_normal(dims) * scale).astype(np.float32)  # noqa: E731
    if shape.kind == "attention":
        mask = np.arange(shape.t) < shape.t - min(4, shape.t // 4)
        return {"q": r(1, shape.s, shape.heads, shape.head_dim), "k": r(1, shape.t, shape.kv_heads, shape.head_dim),
                "v": r(1, shape.t, shape.kv_heads, shape.head_dim), "mask": mask[None]}
    w = r(shape.k, shape.n, scale=shape.k ** -0.5)
    if shape.kind == "residual":
        return {"res": r(1, shape.s, shape.n), "y": r(1, shape.s, shape.k), "gate": r(shape.n), "w": w, "b": r(shape.n)}
    return {"x": r(1, shape.s, shape.k), "shift": r(shape.k), "scale": r(shape.k, scale=0.1), "w": w, "b": r(shape.n)}


def kernel_fn(shape: Shape, blocks: dict):
    """The Pallas kernel of `shape` with `blocks`, as a function of `make_inputs`' dict."""
    from atvla_jax.kernels import attention as fa
    from atvla_jax.kernels import dense as fd
    if shape.kind == "attention":
        def attention(a):
            t = fa.padded_length(shape.t, blocks["block_t"])
            return fa.pallas_attention(a["q"], fa.pad_keys(a["k"], t), fa.pad_keys(a["v"], t),
                                      fa.key_bias(a["mask"], t), block_t=blocks["block_t"])
        return attention
    if shape.kind == "residual":
        return lambda a: fd.residual_dense(a["res"], a["y"], a["gate"], a["w"], a["b"], **blocks)
    act = "gelu" if shape.kind == "modulated_gelu" else None
    return lambda a: fd.modulated_dense(a["x"], a["shift"], a["scale"], a["w"], a["b"], act, **blocks)


def reference_fn(shape: Shape):
    """The jnp definition of `shape`'s kernel (what XLA runs with `Compute(expert_dense="jnp")`)."""
    import jax

    from atvla_jax.attention import attend, head_major
    from atvla_jax.layers import layer_norm
    if shape.kind == "attention":
        return lambda a: attend(a["q"], *head_major(a["k"], a["v"]), a["mask"])[0]
    if shape.kind == "residual":
        return lambda a: a["res"] + a["gate"] * (a["y"] @ a["w"] + a["b"])

    def modulated(a):
        y = (layer_norm({}, a["x"]) * (1 + a["scale"]) + a["shift"]) @ a["w"] + a["b"]
        return jax.nn.gelu(y, approximate=True) if shape.kind == "modulated_gelu" else y
    return modulated


def weight_bytes(shape: Shape, itemsize: int) -> int:
    """Bytes a call must read at least: the weight (dense) or the keys and values (attention)."""
    if shape.kind == "attention":
        return 2 * shape.t * shape.kv_heads * shape.head_dim * itemsize
    return shape.k * shape.n * itemsize


def profile_name(shape: Shape, blocks: dict) -> str:
    """The name the Pallas kernel of `shape` with `blocks` has in a profile."""
    from atvla_jax.kernels import attention as fa
    from atvla_jax.kernels import dense as fd
    if shape.kind == "attention":
        t = fa.padded_length(shape.t, blocks["block_t"])
        return fa.kernel_name(shape.s, t, shape.heads, shape.kv_heads, shape.head_dim, min(blocks["block_t"], t))
    kind = {"modulated": "modulated_dense", "modulated_gelu": "modulated_dense_gelu", "residual": "residual_dense"}
    return fd.kernel_name(kind[shape.kind], shape.s, shape.k, shape.n, blocks["block_n"], blocks["block_k"])


def device_us_by_name(trace: str, calls: int) -> dict[str, float]:
    """Mean device us per call of each kernel name in the `trace` file (empty on CPU)."""
    import collections

    from atvla_jax.bench.trace_summary import device_events, load_events
    total = collections.defaultdict(float)
    for _, dur, name in device_events(load_events(trace), "Stream"):
        total[name] += dur
    return {name: t / calls for name, t in total.items()}


def traced(fn, calls: int) -> dict[str, float]:
    """Run `fn()` `calls` times (block_until_ready) under `jax.profiler`; `device_us_by_name` of the trace."""
    import jax

    from atvla_jax.bench.trace_summary import record

    def run():
        for _ in range(calls):
            jax.block_until_ready(fn())
    return record(run, lambda trace: device_us_by_name(trace, calls))


def run(args) -> dict:
    import jax
    jax.config.update("jax_platforms", "cuda" if args.device == "gpu" else "cpu")
    import jax.numpy as jnp
    import numpy as np

    from atvla_jax import config
    from atvla_jax.bench.timing import time_calls

    device = jax.devices()[0]
    dtype = jnp.dtype({"bf16": "bfloat16", "f32": "float32"}[args.dtype])
    cfg = config.get(args.config)
    on_gpu = device.platform == "gpu"
    print(f"[kernel_bench] {cfg.name} on {device.platform}:{device.device_kind}, jax {jax.__version__}, {dtype.name}, "
          f"batch 1, {'device time from a profile' if on_gpu else 'wall time (Pallas interpreter: not a speed)'}",
          flush=True)
    result = {"config": cfg.name, "device": f"{device.platform}:{device.device_kind}", "jax": jax.__version__,
              "dtype": dtype.name, "calls": args.calls, "timing": "device" if on_gpu else "wall", "shapes": []}
    shapes = [s for s in block_shapes(cfg) if not args.shapes or s.name in args.shapes]
    for shape in shapes:
        inputs = {k: jax.device_put(jnp.asarray(v, dtype if v.dtype == np.float32 else v.dtype), device)
                  for k, v in make_inputs(shape, dtype).items()}
        exact = reference_fn(shape)({k: jnp.asarray(v, jnp.float32) if v.dtype == dtype else v
                                     for k, v in inputs.items()})
        entry = {**dataclasses.asdict(shape), "bytes": weight_bytes(shape, dtype.itemsize), "rows": []}
        compiled = []
        for blocks in ([None] + candidates(shape))[: None if args.max_candidates is None else args.max_candidates + 1]:
            row = {"impl": "jnp" if blocks is None else "pallas", "blocks": blocks or {}}
            fn = jax.jit(reference_fn(shape) if blocks is None else kernel_fn(shape, blocks))
            try:
                out = jax.block_until_ready(fn(inputs))
                row["max_abs_err"] = float(jnp.max(jnp.abs(out.astype(jnp.float32) - exact)))
                row["wall_p50_us"] = float(np.median(time_calls(fn, [(inputs,)], 0, args.calls)[0]) * 1e6)
                compiled.append((row, fn))
            except Exception as e:  # a tiling this backend rejects is reported, not fatal
                row["error"] = f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"
            entry["rows"].append(row)
        if on_gpu and compiled:
            _device_times(shape, compiled, inputs, args.calls)
        for row in entry["rows"]:  # on GPU device time only (a kernel missing from the trace gets none)
            us = row.get("device_us") if on_gpu else row.get("wall_p50_us")
            if us:
                row["us"] = us
                row["gb_per_s"] = entry["bytes"] / (us * 1e-6) / 1e9
        result["shapes"].append(entry)
        print(format_shape(entry), flush=True)
        with open(args.json or f"kernel_bench_{cfg.name}_{args.device}.json", "w") as fh:  # after each shape:
            json.dump(result, fh, indent=1)  # a time box that cuts the run short keeps what finished
    return result


def _device_times(shape: Shape, compiled: list, inputs: dict, calls: int):
    """Fill each row's `device_us`: the Pallas rows from one trace (told apart by kernel name), the jnp row
    (XLA's kernels) from its own (the busy time of all its kernels)."""
    pallas = [(row, fn) for row, fn in compiled if row["impl"] == "pallas"]
    per_name = traced(lambda: [fn(inputs) for _, fn in pallas], calls) if pallas else {}
    for row, _ in pallas:
        name = profile_name(shape, row["blocks"])
        match = [us for kernel, us in per_name.items() if name in kernel]
        if match:
            row["device_us"] = sum(match)
    for row, fn in compiled:
        if row["impl"] == "jnp":
            row["device_us"] = sum(traced(lambda: fn(inputs), calls).values())


def format_shape(entry: dict) -> str:
    dims = (f"S {entry['s']} x K {entry['k']} -> N {entry['n']}" if entry["kind"] != "attention" else
            f"S {entry['s']} x {entry['heads']} heads over T {entry['t']} x {entry['kv_heads']} kv heads")
    lines = [f"{entry['name']} ({entry['kind']}: {dims}; {entry['bytes'] / 2**20:.2f} MiB read)"]
    ok = [r for r in entry["rows"] if "us" in r]
    best = min((r for r in ok if r["impl"] == "pallas"), key=lambda r: r["us"], default=None)
    for r in entry["rows"]:
        blocks = " ".join(f"{k[6:]}={v}" for k, v in r["blocks"].items()) or "-"
        if "error" in r:
            lines.append(f"  {r['impl']:6s} {blocks:18s} ERROR {r['error']}")
            continue
        if "us" not in r:
            lines.append(f"  {r['impl']:6s} {blocks:18s} not in the trace (wall p50 {r['wall_p50_us']:.1f} us)")
            continue
        mark = "  <- fastest Pallas" if r is best else ""
        lines.append(f"  {r['impl']:6s} {blocks:18s} {r['us']:10.1f} us {r['gb_per_s']:8.1f} GB/s  "
                     f"err {r['max_abs_err']:.1e}{mark}")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m atvla_jax.bench.kernel_bench", description=__doc__.splitlines()[0])
    p.add_argument("--config", default="go1")
    p.add_argument("--device", default="gpu", choices=("cpu", "gpu"))
    p.add_argument("--dtype", default="bf16", choices=("bf16", "f32"))
    p.add_argument("--calls", type=int, default=20, help="timed calls per candidate (after one warm-up call)")
    p.add_argument("--shapes", nargs="*", default=None, help="only these shapes (names as printed)")
    p.add_argument("--max-candidates", type=int, default=None, help="at most this many tilings per shape")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    if args.calls < 1:
        p.error(f"--calls must be >= 1, got {args.calls}")
    run(args)


if __name__ == "__main__":
    main()
