"""Pallas kernels for the action expert's dense layers at serving batch: each sub-layer in one launch.

At batch 1 the fast stream's DiT blocks run ~50 small XLA kernels each (the GPU is launch-bound, not
bandwidth-bound: docs/performance.md). These two kernels fold the adaLN pieces into the matmuls:

- `modulated_dense`: `act(LN(x) * (1 + scale) + shift) @ w + b)` -- LayerNorm statistics, modulation,
  matmul, bias and optional tanh-GELU in one kernel (the q/k/v, cross-attention query and first MLP layer);
- `residual_dense`: `res + gate * (y @ w + b)` -- matmul, bias and the gated residual (the attention
  outputs and the second MLP layer).

Grid: (batch, N / block_n); program (b, j) owns one sample's S rows and `block_n` output columns and
walks K in `block_k` chunks (f32 accumulation); blocks larger than their dim shrink to it, and block_n
defaults to N / 128 clamped to [16, 64]. Triton wants power-of-2 blocks, so S (rows per sample),
block_n and block_k must be powers of 2 >= 16 and divide their dims. `shift`, `scale` and `gate` are
vectors shared by the batch (one flow time per Euler step, as in the fast stream). On CPU the kernels
run in Pallas' interpreter (for the equivalence tests); on GPU they compile through Triton.

`modulated_op` and `residual_op` are the two kernels behind the interface of `dit_block.DenseOps` (the
modulation vectors `[1, K]` of one flow time), which is how `dit_block` runs them in its one body.
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

LN_EPS = 1e-6  # layers.layer_norm's
GELU_C = (2.0 / math.pi) ** 0.5
# Triton's compiler parameters also pick Pallas' Triton backend (its GPU default is Mosaic GPU, whose
# async copies cap a block at 256 elements per dimension)
TRITON = plgpu.CompilerParams(num_warps=4, num_stages=2)


def check_block(name: str, value: int, dim: int, what: str):
    """Triton's rule for a block: a power of 2, >= 16 (its dot's minimum), dividing its dim."""
    if value < 16 or value & (value - 1) or dim % value:
        raise ValueError(f"{name}={value} must be a power of 2 >= 16 dividing {what}={dim}")


def pow2_block(n: int) -> int:
    """The smallest power of 2 >= max(n, 16): a length Triton can tile (pad to it)."""
    return max(16, 1 << (n - 1).bit_length())


def block_slice(i, size: int):
    """The `i`-th block of `size` elements along a ref's axis, as a Pallas slice."""
    return pl.dslice(pl.multiple_of(i * size, size), size)


def _blocks(s: int, k: int, n: int, block_n: int | None, block_k: int) -> tuple[int, int]:
    """The block sizes to run (shrunk to their dims), checked against Triton's power-of-2 rule. By default
    block_n = N / 128 clamped to [16, 64]: at batch 1 that gives 64-128 programs, so most SMs stream a
    slab of the weight (the layer is bandwidth-bound)."""
    if block_n is None:
        block_n = min(64, max(16, 1 << max(0, (n // 128).bit_length() - 1)))
    block_n, block_k = min(block_n, n), min(block_k, k)
    check_block("rows per sample S", s, s, "S")
    check_block("block_n", block_n, n, "N")
    check_block("block_k", block_k, k, "K")
    return block_n, block_k


def kernel_name(kind: str, s: int, k: int, n: int, block_n: int, block_k: int) -> str:
    """The kernel's name in profiles: its kind, S x K x N and blocks (`modulated_dense_32x1024x2048_n16_k128`),
    so a trace's per-kernel times read as one layer shape and tiling each."""
    return f"{kind}_{s}x{k}x{n}_n{block_n}_k{block_k}"


def dot(a: jax.Array, b: jax.Array, trans_b: bool = False) -> jax.Array:
    """`a @ b` (or `a @ b.T`) of 2-D blocks with f32 accumulation, as Triton's `tl.dot` (spelled as
    `lax.dot_general`: Pallas' own `dot` has moved between modules across JAX versions)."""
    dims = (((1,), (1 if trans_b else 0,)), ((), ()))
    return jax.lax.dot_general(a, b, dims, preferred_element_type=jnp.float32)


def interpret_mode() -> bool:
    """Pallas kernels compile through Triton on GPU and run in Pallas' interpreter elsewhere."""
    return jax.default_backend() != "gpu"


def _modulated_kernel(x_ref, shift_ref, scale_ref, w_ref, b_ref, o_ref, *, block_k: int, activation: str | None):
    s, k = x_ref.shape
    n_chunks = k // block_k

    def chunk(i):
        return block_slice(i, block_k)

    def stats(i, acc):
        xc = x_ref[:, chunk(i)].astype(jnp.float32)
        return acc[0] + xc.sum(-1), acc[1] + (xc * xc).sum(-1)

    zero = jnp.zeros((s,), jnp.float32)
    total, total_sq = jax.lax.fori_loop(0, n_chunks, stats, (zero, zero))
    mean = total / k
    rstd = jax.lax.rsqrt(jnp.maximum(total_sq / k - mean * mean, 0.0) + LN_EPS)
    mean, rstd = mean[:, None], rstd[:, None]

    def matmul(i, acc):
        xc = (x_ref[:, chunk(i)].astype(jnp.float32) - mean) * rstd
        xc = xc * (1.0 + scale_ref[chunk(i)].astype(jnp.float32)) + shift_ref[chunk(i)].astype(jnp.float32)
        return acc + dot(xc.astype(w_ref.dtype), w_ref[chunk(i), :])

    y = jax.lax.fori_loop(0, n_chunks, matmul, jnp.zeros(o_ref.shape, jnp.float32))
    y = y + b_ref[...].astype(jnp.float32)
    if activation == "gelu":  # jax.nn.gelu(approximate=True), spelled out in ops Triton lowers
        y = 0.5 * y * (1.0 + jnp.tanh(GELU_C * (y + 0.044715 * y * y * y)))
    o_ref[...] = y.astype(o_ref.dtype)


def _residual_kernel(res_ref, y_ref, gate_ref, w_ref, b_ref, o_ref, *, block_k: int):
    k = y_ref.shape[1]

    def matmul(i, acc):
        c = block_slice(i, block_k)
        return acc + dot(y_ref[:, c].astype(w_ref.dtype), w_ref[c, :])

    out = jax.lax.fori_loop(0, k // block_k, matmul, jnp.zeros(o_ref.shape, jnp.float32))
    out = res_ref[...].astype(jnp.float32) + gate_ref[...].astype(jnp.float32) * (out + b_ref[...].astype(jnp.float32))
    o_ref[...] = out.astype(o_ref.dtype)


def _specs(s: int, k: int, block_n: int):
    rows = pl.BlockSpec((pl.squeezed, s, k), lambda i, j: (i, 0, 0))  # one sample's rows, all of K
    vec_k = pl.BlockSpec((k,), lambda i, j: (0,))
    weight = pl.BlockSpec((k, block_n), lambda i, j: (0, j))
    vec_n = pl.BlockSpec((block_n,), lambda i, j: (j,))
    out = pl.BlockSpec((pl.squeezed, s, block_n), lambda i, j: (i, 0, j))
    return rows, vec_k, weight, vec_n, out


@functools.partial(jax.jit, static_argnames=("activation", "block_n", "block_k"))
def modulated_dense(x: jax.Array, shift: jax.Array, scale: jax.Array, w: jax.Array, b: jax.Array | None = None,
                    activation: str | None = None, *, block_n: int | None = None, block_k: int = 128) -> jax.Array:
    """`act((LN(x) * (1 + scale) + shift) @ w + b)`: x `[B, S, K]`, shift and scale `[K]`, w `[K, N]`,
    b `[N]` or None, activation None | "gelu" -> `[B, S, N]` in x's dtype (LN without affine, eps 1e-6)."""
    bsz, s, k = x.shape
    n = w.shape[1]
    if w.shape[0] != k or shift.shape != (k,) or scale.shape != (k,):
        raise ValueError(f"modulated_dense: x {x.shape}, shift {shift.shape}, scale {scale.shape}, w {w.shape}")
    if activation not in (None, "gelu"):
        raise ValueError(f"activation={activation!r}: expected None or 'gelu'")
    block_n, block_k = _blocks(s, k, n, block_n, block_k)
    b = jnp.zeros((n,), x.dtype) if b is None else b
    rows, vec_k, weight, vec_n, out = _specs(s, k, block_n)
    return pl.pallas_call(
        functools.partial(_modulated_kernel, block_k=block_k, activation=activation),
        out_shape=jax.ShapeDtypeStruct((bsz, s, n), x.dtype), grid=(bsz, n // block_n),
        in_specs=[rows, vec_k, vec_k, weight, vec_n], out_specs=out, interpret=interpret_mode(), compiler_params=TRITON,
        name=kernel_name("modulated_dense" + ("_gelu" if activation else ""), s, k, n, block_n, block_k))(x, shift, scale, w, b)


@functools.partial(jax.jit, static_argnames=("block_n", "block_k"))
def residual_dense(res: jax.Array, y: jax.Array, gate: jax.Array, w: jax.Array, b: jax.Array | None = None,
                   *, block_n: int | None = None, block_k: int = 128) -> jax.Array:
    """`res + gate * (y @ w + b)`: res `[B, S, N]`, y `[B, S, K]`, gate `[N]`, w `[K, N]`, b `[N]` or None
    -> `[B, S, N]` in res's dtype."""
    bsz, s, k = y.shape
    n = w.shape[1]
    if w.shape[0] != k or res.shape != (bsz, s, n) or gate.shape != (n,):
        raise ValueError(f"residual_dense: res {res.shape}, y {y.shape}, gate {gate.shape}, w {w.shape}")
    block_n, block_k = _blocks(s, k, n, block_n, block_k)
    b = jnp.zeros((n,), res.dtype) if b is None else b
    rows, _, weight, vec_n, out = _specs(s, k, block_n)
    return pl.pallas_call(
        functools.partial(_residual_kernel, block_k=block_k),
        out_shape=jax.ShapeDtypeStruct((bsz, s, n), res.dtype), grid=(bsz, n // block_n),
        in_specs=[out, rows, vec_n, weight, vec_n], out_specs=out, interpret=interpret_mode(), compiler_params=TRITON,
        name=kernel_name("residual_dense", s, k, n, block_n, block_k))(res, y, gate, w, b)


def _shared(v: jax.Array, what: str) -> jax.Array:
    """A modulation vector `[1, K]` (one flow time for the batch) as the kernels' `[K]`."""
    if v.shape[0] != 1:
        raise ValueError(f"expert_dense='pallas' needs one flow time for the batch ({what} {v.shape}); training "
                         "samples a time per sample: train with expert_dense='jnp'")
    return v[0]


def modulated_op(x, shift, scale, w, b=None, activation=None):
    """`dit_block.DenseOps.modulated` as `modulated_dense`: shift and scale `[1, K]`."""
    return modulated_dense(x, _shared(shift, "shift"), _shared(scale, "scale"), w, b, activation)


def residual_op(res, y, gate, w, b=None):
    """`dit_block.DenseOps.residual` as `residual_dense`: gate `[1, N]`."""
    return residual_dense(res, y, _shared(gate, "gate"), w, b)
