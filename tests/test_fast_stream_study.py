"""`fast_stream_study`: the kernel-launch count counts a while body once per trip; the fastest variant's
settings map onto serve_bench's arguments."""
import jax
import jax.numpy as jnp

from atvla_jax import config
from atvla_jax.bench.fast_stream_study import best_serve_bench_args, count_launches, serve_bench_args, variants
from atvla_jax.bench.serve_bench import compute_of, parse_args


def _compiled(unroll: bool):
    def f(x, w):
        step = lambda i, x: jnp.tanh(x @ w) + x  # noqa: E731
        if unroll:
            for i in range(5):
                x = step(i, x)
            return x
        return jax.lax.fori_loop(0, 5, step, x)

    x, w = jnp.ones((4, 8)), jnp.ones((8, 8))
    return jax.jit(f).lower(x, w).compile().as_text()


def test_fori_loop_launches_count_each_trip_like_the_unrolled_program():
    looped, unrolled = count_launches(_compiled(False)), count_launches(_compiled(True))
    assert unrolled >= 10  # a matmul and a fused tanh + add per step
    # counted once per trip (plus the loop's own counter and condition), not once per loop
    assert unrolled <= looped <= unrolled + 3 * 6


def test_best_variant_becomes_serve_bench_arguments_that_parse():
    fastest = "unrolled + Pallas dense + cuDNN + graphs"
    rows = []
    for name, overrides, options in variants("gpu", config.get("sim_small")):
        # the shape-changing variants (1 flow step, half the layers) are fastest but cannot be served as go1
        p50 = 1.0 if "flow step" in name or "expert layers" in name else 2.0 if name == fastest else 10.0
        rows.append({"variant": name, "p50_ms": p50, "serve_bench_args": serve_bench_args(overrides, options)})
    assert [r["serve_bench_args"] for r in rows if r["p50_ms"] == 1.0] == [None, None]
    best = best_serve_bench_args({"rows": rows})
    assert best[:5] == ["--unroll-steps", "--attention-impl", "cudnn", "--expert-kernels", "pallas"]
    assert best[5] == "--xla-flags" and "--xla_gpu_enable_command_buffer=" in best[6]
    assert best_serve_bench_args({"rows": [{"variant": "x", "error": "boom", "serve_bench_args": []}]}) == []
    args = parse_args(["--config", "go1", *best])  # serve_bench reads them back as the same settings
    assert args.unroll_steps and args.attention_impl == "cudnn" and args.expert_kernels == "pallas"
    assert args.xla_flags == best[6]
    assert compute_of(args) == config.Compute(unroll_steps=True, expert_attention="cudnn", expert_dense="pallas")
    # the flag values from before config.Compute ("xla" for two different things) still read as they meant
    old = compute_of(parse_args(["--attention-impl", "xla", "--expert-kernels", "xla", "--dtype", "bf16"]))
    assert old == config.Compute(dtype="bfloat16", expert_attention="dot_product", expert_dense="jnp")


def test_only_names_variants_of_the_set_and_the_optimized_program_can_be_written(tmp_path):
    import gzip

    import pytest

    from atvla_jax.bench.fast_stream_study import main, write_hlo
    with pytest.raises(SystemExit, match=r"not all are variants of 'serving', which are \['baseline \(fori\)', '1 Euler"):
        main(["--config", "sim_small", "--device", "cpu", "--variants", "serving", "--only", "1 Euler step", "no such"])
    text = jax.jit(lambda x: jnp.concatenate([x, x]) * 2).lower(jnp.ones(3)).compile().as_text()
    path = write_hlo(str(tmp_path / "hlo"), "1 Euler step, head-major cache", text)
    assert path.endswith("1_Euler_step_head_major_cache.hlo.txt.gz")
    with gzip.open(path, "rt") as fh:
        assert fh.read() == text
