"""The kernel-launch count of `fast_stream_study` counts a while body once per trip."""
import jax
import jax.numpy as jnp

from atvla_jax.fast_stream_study import count_launches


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
