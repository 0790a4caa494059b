"""What the benchmarks share: timed calls and their percentiles, measured floors, random inputs.

Imports JAX inside the functions: a CLI sets `XLA_FLAGS` and the platform before the backend starts.
"""
from __future__ import annotations

import re
import resource
import time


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


def program_dot_flops(jitted, *args, **kwargs):
    """Matmul FLOPs of one call of `jitted(*args, **kwargs)`, counted on its lowered program (`dot_flops`; no compile,
    so abstract args, `jax.ShapeDtypeStruct`s, do)."""
    return dot_flops(jitted.lower(*args, **kwargs).as_text())


def program_flops(jitted, *args, **kwargs):
    """FLOPs XLA counts for one call, from the HLO cost analysis of the lowered program (no compile). On the GPU it
    can undercount (`dot_flops`); the compute floors use `program_dot_flops`."""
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
    """Bytes of all leaves of `tree`."""
    import jax

    return sum(int(x.size) * x.dtype.itemsize for x in jax.tree.leaves(tree))


def peak_memory(device):
    """Peak memory of `device` (its allocator's figure; on CPU the process's peak RSS)."""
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
    """Random observations of `cfg` for `batch` samples (half the instruction is padding)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    s = cfg.image_size
    instruction = rng.integers(1, cfg.vocab_size, (batch, cfg.max_text_tokens)).astype(np.int32)
    instruction[:, cfg.max_text_tokens // 2:] = 0
    return {
        "images": rng.random((batch, cfg.n_cameras, s, s, 3), np.float32),
        "instruction": instruction,
        "state": rng.standard_normal((batch, cfg.state_dim)).astype(np.float32),
        "tactile": {cfg.tactile_format: rng.random((batch, *cfg.tactile_shape()), np.float32)},
    }


_NAME = r'("[^"]+"|[\w.$-]+)'  # a symbol: @main, @"<lambda>"
_FUNC = re.compile(r"func\.func\s+(?:public\s+|private\s+)?@" + _NAME + r"\s*\(")
_CALL = re.compile(r"\bcall\s+@" + _NAME + r"\s*\(")
_DOT = re.compile(r"stablehlo\.dot(?:_general)?\b(?P<attrs>[^\n]*?):\s*\((?P<lhs>tensor<[^>]*>),\s*(?P<rhs>tensor<[^>]*>)\)"
                  r"\s*->\s*(?P<out>tensor<[^>]*>)")
_CONTRACT = re.compile(r"contracting_dims\s*=\s*\[(?P<lhs>[\d,\s]*)\]\s*x|lhs_contracting_dimensions\s*=\s*\[(?P<glhs>[\d,\s]*)\]")


def _shape(tensor_type: str) -> list[int]:
    """[3, 256, 1024] from "tensor<3x256x1024xbf16>" (a scalar: [])."""
    return [int(d) for d in tensor_type[len("tensor<"):-1].split("x")[:-1]]


def dot_flops(stablehlo_text: str) -> float:
    """Matmul FLOPs (2 x output elements x contracted size, summed over every dot / dot_general) of one call of a
    lowered program's StableHLO text (`jax.jit(f).lower(...).as_text()`), following `call`s into the functions they
    call (a function called twice counts twice). The body of a while loop (`lax.fori_loop`, `lax.scan`) counts once.

    Counted from the program before XLA optimises it, so the same on every backend. XLA:GPU's own cost analysis
    (JAX 0.11.2, one H100) gave go1's slow stream 0.41 TFLOP against the 3.12 of its dots (this count; XLA:CPU: 3.13),
    while it counted the fast stream right (0.115): likely it misses the GEMMs handed to cuBLAS.
    """
    funcs, name, body = {}, None, []
    for line in stablehlo_text.splitlines():
        m = _FUNC.search(line)
        if m:
            if name is not None:
                funcs[name] = "\n".join(body)
            name, body = m.group(1), []
        body.append(line)
    if name is not None:
        funcs[name] = "\n".join(body)
    if not funcs:
        raise ValueError("dot_flops: no func.func in the text (expected a lowered program's StableHLO)")

    own, calls = {}, {}
    for fn, text in funcs.items():
        flops = 0.0
        for d in _DOT.finditer(text):
            lhs, out = _shape(d.group("lhs")), _shape(d.group("out"))
            c = _CONTRACT.search(d.group("attrs"))
            if c is None:  # plain stablehlo.dot: (m, k) x (k, n) or (k,) x (k, ...)
                contracted = lhs[-1] if lhs else 1
            else:
                dims = c.group("lhs") if c.group("lhs") is not None else c.group("glhs")
                contracted = 1
                for i in (int(x) for x in dims.replace(" ", "").split(",") if x):
                    contracted *= lhs[i]
            n_out = 1
            for s in out:
                n_out *= s
            flops += 2.0 * n_out * contracted
        own[fn] = flops
        calls[fn] = _CALL.findall(text)

    memo = {}

    def total(fn, depth=0):
        if fn not in memo:
            if depth > 100:
                raise ValueError(f"dot_flops: calls nested deeper than 100 at @{fn}")
            memo[fn] = own.get(fn, 0.0) + sum(total(c, depth + 1) for c in calls.get(fn, ()) if c in funcs)
        return memo[fn]
    entry = "main" if "main" in funcs else next(iter(funcs))
    return total(entry)
