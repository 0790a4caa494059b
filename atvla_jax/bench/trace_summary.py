"""Summarise a JAX profiler trace: how much of a call the device spends in kernels, and in which.

    with jax.profiler.trace(log_dir, create_perfetto_trace=True): ...   # N calls, each block_until_ready
    summary = summarize(find_trace(log_dir), calls=N)

Reads the Perfetto JSON (`perfetto_trace.json.gz`, times in microseconds) that `jax.profiler.trace` writes.
The device lines are the threads named `Stream ...` of the processes named `/device:...` (one event per
kernel or memcpy on a CUDA stream). On a machine with no device process (CPU) it summarises nothing and
says so (`device_events == 0`): the host lines of a CPU trace are thread-pool regions, not kernels.

Per call it gives the kernels launched, the device busy time (the union of kernel intervals) and the span
of the call on the device (its `XLA Modules` event when the trace has one per call, else first kernel start
to last kernel end over all calls); busy / span is how much of the span kernels fill, the rest is gaps
between kernels (launch latency). Kernels are grouped by kind (GEMM, attention, copy, other fusion) from their names.
"""
from __future__ import annotations

import collections
import glob
import gzip
import json
import os

KINDS = (  # (kind, name fragments, lower case); first match wins
    ("attention", ("fmha", "flash", "cudnn", "attention", "sdpa")),
    ("gemm", ("_dense", "gemm", "cublas", "cutlass", "xmma", "matmul", "dot", "sm90_", "sm80_", "wgmma")),
    ("copy", ("memcpy", "memset", "copy", "transpose")),
)


def kernel_kind(name: str) -> str:
    """"gemm" | "attention" | "copy" | "other" from a kernel's name."""
    low = name.lower()
    for kind, fragments in KINDS:
        if any(f in low for f in fragments):
            return kind
    return "other"


def record(run, read):
    """Call `run()` under `jax.profiler` (Perfetto trace into a temporary folder) and return `read(path)` of
    the trace; the trace itself is deleted (it can be tens of MB)."""
    import shutil
    import tempfile

    import jax
    log_dir = tempfile.mkdtemp(prefix="atvla_trace_")
    try:
        with jax.profiler.trace(log_dir, create_perfetto_trace=True):
            run()
        return read(find_trace(log_dir))
    finally:
        shutil.rmtree(log_dir, ignore_errors=True)


def find_trace(log_dir: str) -> str:
    """The newest `perfetto_trace.json.gz` under `log_dir` (FileNotFoundError if there is none)."""
    found = glob.glob(os.path.join(log_dir, "**", "perfetto_trace.json.gz"), recursive=True)
    if not found:
        raise FileNotFoundError(f"no perfetto_trace.json.gz under {log_dir}: trace with create_perfetto_trace=True")
    return max(found, key=os.path.getmtime)


def load_events(path: str) -> list[dict]:
    opener = gzip.open if path.endswith(".gz") else open
    with opener(path, "rt") as fh:
        data = json.load(fh)
    return data["traceEvents"] if isinstance(data, dict) else data


def device_events(events: list[dict], line: str) -> list[tuple[float, float, str]]:
    """(start us, duration us, name) of every event on the device threads whose name starts with `line`
    ("Stream": kernels and memcpys; "XLA Modules": one event per executable run), sorted by start."""
    processes = {e["pid"]: e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    threads = {(e["pid"], e["tid"]): e["args"]["name"] for e in events
               if e.get("ph") == "M" and e.get("name") == "thread_name"}
    devices = {pid for pid, name in processes.items() if name.startswith("/device:")}
    out = [(float(e["ts"]), float(e.get("dur", 0.0)), e.get("name", "?")) for e in events
           if e.get("ph") == "X" and e.get("pid") in devices
           and threads.get((e["pid"], e.get("tid")), "").startswith(line)]
    return sorted(out)


def busy_time(intervals: list[tuple[float, float, str]]) -> float:
    """Length of the union of [start, start + duration) intervals (us); overlapping kernels count once."""
    total, end = 0.0, float("-inf")
    for start, dur, _ in intervals:
        stop = start + dur
        if stop <= end:
            continue
        total += stop - max(start, end)
        end = stop
    return total


def summarize(path: str, calls: int, top: int = 12) -> dict:
    """Per-call kernel figures of a trace of `calls` identical calls (see the module docstring)."""
    if calls < 1:
        raise ValueError(f"calls must be >= 1, got {calls}")
    events = load_events(path)
    kernels = device_events(events, "Stream")
    out = {"trace": path, "calls": calls, "device_events": len(kernels)}
    if not kernels:
        return out
    busy = busy_time(kernels)
    # a call's window: its XLA module on the device line when the trace has one, else first-to-last kernel
    modules = device_events(events, "XLA Modules")
    modules = modules if len(modules) == calls else []
    span = (sum(d for _, d, _ in modules) if modules else kernels[-1][0] + kernels[-1][1] - kernels[0][0])
    by_name, by_kind = collections.defaultdict(lambda: [0, 0.0]), collections.defaultdict(lambda: [0, 0.0])
    for _, dur, name in kernels:
        for table, key in ((by_name, name), (by_kind, kernel_kind(name))):
            table[key][0] += 1
            table[key][1] += dur
    durations = sorted(d for _, d, _ in kernels)
    out.update(
        kernels_per_call=len(kernels) / calls,
        busy_ms_per_call=busy / calls / 1e3,
        span_ms_per_call=span / calls / 1e3,
        span_from="XLA Modules" if modules else "kernels",  # "kernels": includes the host gaps between calls
        busy_fraction_of_span=min(1.0, busy / span) if span > 0 else 0.0,
        median_kernel_us=durations[len(durations) // 2],
        kinds={k: {"per_call": n / calls, "ms_per_call": t / calls / 1e3} for k, (n, t) in
               sorted(by_kind.items(), key=lambda kv: -kv[1][1])},
        top_kernels=[{"name": k[:120], "per_call": n / calls, "ms_per_call": t / calls / 1e3, "mean_us": t / n}
                     for k, (n, t) in sorted(by_name.items(), key=lambda kv: -kv[1][1])[:top]],
    )
    return out


def format_summary(s: dict) -> str:
    """A few printable lines of `summarize`'s result."""
    if not s["device_events"]:
        return "  profile: no device kernels in the trace (CPU run: nothing to summarise)"
    lines = [f"  profile: {s['kernels_per_call']:.0f} kernels/call, device busy {s['busy_ms_per_call']:.3f} ms/call "
             f"({100 * s['busy_fraction_of_span']:.0f}% of the kernel span), median kernel {s['median_kernel_us']:.1f} us"]
    lines += [f"    {kind:9s} {v['per_call']:7.0f}/call {v['ms_per_call']:8.3f} ms" for kind, v in s["kinds"].items()]
    lines += [f"    {k['ms_per_call']:8.3f} ms {k['per_call']:6.0f}x {k['mean_us']:7.1f} us  {k['name'][:70]}"
              for k in s["top_kernels"][:8]]
    return "\n".join(lines)


def profile_calls(compiled, sets, calls: int) -> dict:
    """Trace `calls` calls of `compiled` (rotating over `sets`) and summarise the device kernels."""
    import jax

    def run():
        for i in range(calls):
            jax.block_until_ready(compiled(*sets[i % len(sets)]))
    try:
        summary = record(run, lambda path: summarize(path, calls))
        summary.pop("trace")
        return summary
    except Exception as e:  # the profile is extra: a backend without a tracer still gets its timings
        return {"error": f"{type(e).__name__}: {str(e).splitlines()[0][:300]}"}
