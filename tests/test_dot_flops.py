"""bench.timing.dot_flops: matmul FLOPs counted on a lowered program, the compute floor of serve_bench."""
import jax
import jax.numpy as jnp
import pytest

from atvla_jax.bench.timing import dot_flops, program_dot_flops, program_flops


def lowered_text(f, *args):
    return jax.jit(f).lower(*args).as_text()


def test_plain_matmul():
    a, b = jnp.ones((8, 16)), jnp.ones((16, 4))
    assert dot_flops(lowered_text(lambda a, b: a @ b, a, b)) == 2 * 8 * 4 * 16


def test_batched_einsum_with_two_contracted_dims():
    a, b = jnp.ones((3, 5, 6, 7)), jnp.ones((3, 6, 7, 2))
    f = lambda a, b: jnp.einsum("bikl,bklj->bij", a, b)  # noqa: E731
    assert dot_flops(lowered_text(f, a, b)) == 2 * (3 * 5 * 2) * (6 * 7)


def test_a_nested_function_called_twice_counts_twice():
    inner = jax.jit(lambda x, w: jnp.tanh(x @ w))
    x, w = jnp.ones((4, 8)), jnp.ones((8, 8))
    f = lambda x, w: inner(inner(x, w), w)  # noqa: E731
    assert dot_flops(lowered_text(f, x, w)) == 2 * (2 * 4 * 8 * 8)


def test_a_loop_body_counts_once():
    x, w = jnp.ones((4, 8)), jnp.ones((8, 8))
    f = lambda x, w: jax.lax.fori_loop(0, 5, lambda i, y: y @ w, x)  # noqa: E731
    assert dot_flops(lowered_text(f, x, w)) == 2 * 4 * 8 * 8


def test_agrees_with_xla_cpu_on_a_matmul_program_and_takes_abstract_args():
    w1, w2 = jax.ShapeDtypeStruct((64, 128), jnp.float32), jax.ShapeDtypeStruct((128, 32), jnp.float32)
    x = jax.ShapeDtypeStruct((16, 64), jnp.float32)
    f = jax.jit(lambda x, w1, w2: (x @ w1) @ w2)
    expect = 2 * 16 * 128 * 64 + 2 * 16 * 32 * 128
    assert program_dot_flops(f, x, w1, w2) == expect
    assert program_flops(f, x, w1, w2) == pytest.approx(expect, rel=0.01)


def test_not_stablehlo_is_a_clear_error():
    with pytest.raises(ValueError, match="no func.func"):
        dot_flops("HloModule m\nENTRY e { ROOT c = f32[] constant(0) }")
