"""trace_summary: exact per-call figures on a hand-made Perfetto trace, and a real CPU trace has no kernels."""
import gzip
import json

import jax
import jax.numpy as jnp
import pytest

from atvla_jax.bench.trace_summary import busy_time, find_trace, kernel_kind, summarize

GPU, HOST, STREAM, MODULES, OPS = 7, 1, 70, 71, 72


def _trace(tmp_path, events):
    meta = [{"ph": "M", "pid": GPU, "name": "process_name", "args": {"name": "/device:GPU:0"}},
            {"ph": "M", "pid": HOST, "name": "process_name", "args": {"name": "/host:CPU"}},
            {"ph": "M", "pid": GPU, "tid": STREAM, "name": "thread_name", "args": {"name": "Stream #7(Compute)"}},
            {"ph": "M", "pid": GPU, "tid": MODULES, "name": "thread_name", "args": {"name": "XLA Modules"}},
            {"ph": "M", "pid": GPU, "tid": OPS, "name": "thread_name", "args": {"name": "XLA Ops"}}]
    path = tmp_path / "plugins" / "profile" / "run" / "perfetto_trace.json.gz"
    path.parent.mkdir(parents=True)
    with gzip.open(path, "wt") as fh:
        json.dump({"traceEvents": meta + events}, fh)
    return str(path)


def _x(pid, tid, ts, dur, name):
    return {"ph": "X", "pid": pid, "tid": tid, "ts": ts, "dur": dur, "name": name}


def test_summary_of_two_calls(tmp_path):
    events = []
    for call, t0 in enumerate((0.0, 1000.0)):
        events += [_x(GPU, MODULES, t0, 100.0, "jit_fast_stream"),
                   _x(GPU, STREAM, t0 + 0, 10.0, "triton_gemm_fusion"),
                   _x(GPU, STREAM, t0 + 20, 5.0, "loop_add_fusion"),
                   _x(GPU, STREAM, t0 + 22, 8.0, "cudnn_fmha_kernel"),  # overlaps the previous by 3 us
                   _x(GPU, STREAM, t0 + 50, 2.0, "Memcpy DtoD"),
                   _x(GPU, OPS, t0, 60.0, "not a kernel line"),
                   _x(HOST, 5, t0, 500.0, "host work")]
    s = summarize(_trace(tmp_path, events), calls=2)
    assert s["device_events"] == 8
    assert s["kernels_per_call"] == 4
    assert s["busy_ms_per_call"] == pytest.approx((10 + 10 + 2) / 1e3)  # 20..30 is one busy interval
    assert s["span_from"] == "XLA Modules" and s["span_ms_per_call"] == pytest.approx(0.1)
    assert s["busy_fraction_of_span"] == pytest.approx(0.22)
    assert s["kinds"]["gemm"] == {"per_call": 1, "ms_per_call": pytest.approx(0.01)}
    assert s["kinds"]["attention"]["per_call"] == 1 and s["kinds"]["copy"]["per_call"] == 1
    assert s["top_kernels"][0]["name"] == "triton_gemm_fusion" and s["top_kernels"][0]["mean_us"] == 10


def test_without_module_line_span_is_first_to_last_kernel(tmp_path):
    events = [_x(GPU, STREAM, 100.0, 10.0, "a"), _x(GPU, STREAM, 150.0, 10.0, "b")]
    s = summarize(_trace(tmp_path, events), calls=1)
    assert s["span_from"] == "kernels" and s["span_ms_per_call"] == pytest.approx(0.06)
    assert s["busy_fraction_of_span"] == pytest.approx(20 / 60)


def test_busy_time_and_kinds():
    assert busy_time([(0, 10, ""), (5, 10, ""), (30, 1, ""), (30.5, 0.2, "")]) == 16
    assert kernel_kind("sm90_xmma_gemm_bf16bf16") == "gemm"
    assert kernel_kind("input_reduce_fusion") == "other"
    with pytest.raises(ValueError, match="calls"):
        summarize("unused", calls=0)


def test_real_cpu_trace_has_no_device_kernels(tmp_path):
    f = jax.jit(lambda x: jnp.tanh(x @ x))
    x = jnp.ones((64, 64))
    f(x).block_until_ready()
    with jax.profiler.trace(str(tmp_path), create_perfetto_trace=True):
        f(x).block_until_ready()
    s = summarize(find_trace(str(tmp_path)), calls=1)
    assert s["device_events"] == 0 and "kernels_per_call" not in s
    with pytest.raises(FileNotFoundError, match="perfetto"):
        find_trace(str(tmp_path / "empty"))
