"""Benchmarks and studies of the policy (none of it is the method; each is a CLI that writes JSON):

- `serve_bench`: compile time, slow / fast / apply latency, peak memory and the floors of one config
  (`python -m atvla_jax.serve_bench`, a thin alias, still works);
- `fast_stream_study`: where the fast stream's time goes, over compute options and XLA flags;
- `kernel_bench`: each Pallas serving kernel (`atvla_jax.kernels`) over its tilings against jnp;
- `trace_summary`: per-call device figures of a `jax.profiler` trace;
- `timing`: what they share (timed calls, percentiles, measured bandwidth and matmul rate, random inputs).
"""
