"""What the benchmarks share: timed calls and their percentiles, measured floors, random inputs.

Imports JAX inside the functions: a CLI sets `XLA_FLAGS` and the platform before the backend starts.
"""
from __future__ import annotations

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
