"""FP8 GEMMs for the slow stream's dense layers (a serving option, `Compute(slow_gemm="fp8")`, issue 16).

Every dense layer of the slow stream's transformer blocks (vision tower and backbone: the fused q/k/v projection,
the output projection, the MLP's two layers; `BLOCK_DENSES`) computes `x @ w` from e4m3 values
(`jnp.float8_e4m3fn`, 3 mantissa bits, largest 448), each tensor with one f32 scale:

- the weight `w [*in, *out]` once, at serve time (`quantize_blocks`, from `serving_params`): `w ~ w_f8 * scale`;
- the activation `x [..., K]` on every call (dynamic): its scale from max |x| over the whole tensor, in f32; or, for
  the layers a LayerNorm feeds (q/k/v and fc1, `LN_FED`; `Compute(slow_gemm="fp8_static")`), a static scale made once
  at serve time from the bound on that LayerNorm's output (`layer_norm_bound`): no reduction per call;
- the product as a dot of the e4m3 operands themselves, `dot(x_f8, w_f8) * (x_scale * w_scale)` on 2-D operands, its
  output in the compute dtype: the direct FP8 GEMM that Flax's FP8 guide recommends now that XLA's pattern-matched
  form (the dequantize-then-dot, `dot(convert(x_f8) * x_scale, convert(w_f8) * w_scale)`) is deprecated. That first
  form was measured on an H200 (JAX 0.11.2, 2026-12-24): XLA did not rewrite it into `__cublas$lt$matmul$f8`; it
  dequantized every weight into a bf16 copy on every call (slow stream 14.3 ms against 9.2 ms native). Off the GPU
  (CPU) XLA converts the operands and runs the same sum of products: the tests there check the GPU's numbers up to
  accumulation order.

Scales are powers of two (the smallest with max |x| / scale <= 448): scaling and unscaling are then exact in any
dtype, bf16 included, and the only error is e4m3's rounding (at most 2^-4 relative, half a step of its mantissa).
In params a layer in this form is `{"w_f8": e4m3 [*out, *in] (the weight transposed), "scale": f32 [], "b": ...}`
instead of `{"w": [*in, *out], "b": ...}`, with `"x_scale": f32 []` added where its activation's scale is static.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from atvla_jax.quantize import quantize_block_denses

E4M3 = jnp.float8_e4m3fn
E4M3_MAX = float(jnp.finfo(E4M3).max)  # 448
# (sub-layer, dense layer, contracted leading axes of its weight) of every dense layer in a slow transformer block
BLOCK_DENSES = (("attn", "qkv", 1), ("attn", "o", 2), ("mlp", "fc1", 1), ("mlp", "fc2", 1))
# (sub-layer, dense layer, the block's LayerNorm that feeds it) of the dense layers whose input is a LayerNorm's output
LN_FED = (("attn", "qkv", "attn_norm"), ("mlp", "fc1", "mlp_norm"))


def pow2_scale(amax: jax.Array) -> jax.Array:
    """The smallest power of two `s` (f32 `[]`) with `amax / s <= 448`; 1 for `amax = 0`."""
    amax = jnp.asarray(amax, jnp.float32)
    _, exponent = jnp.frexp(amax / E4M3_MAX)  # amax / 448 = m * 2^e, m in [0.5, 1): amax / 2^e < 448
    return jnp.where(amax > 0, jnp.ldexp(jnp.float32(1), exponent), jnp.float32(1))


def to_e4m3(x: jax.Array, scale: jax.Array) -> jax.Array:
    """`x / scale` as e4m3, clipped to its range (e4m3fn has no infinity: a value past 448 would become NaN; only a
    non-finite `x`, or one over a static scale's bound, gets there)."""
    return jnp.clip(x.astype(jnp.float32) / scale, -E4M3_MAX, E4M3_MAX).astype(E4M3)


def quantize(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """`x` (any shape) -> (e4m3 values like `x`, f32 scale `[]`) with `x ~ values * scale`."""
    scale = pow2_scale(jnp.max(jnp.abs(x.astype(jnp.float32))))
    return to_e4m3(x, scale), scale


def layer_norm_bound(norm: dict, width: int) -> jax.Array:
    """The largest |y| that `layers.layer_norm(norm, x)` over `width` features can return, for any `x` (f32 `[]`):
    its normalized values are at most sqrt(width - 1) in magnitude (a centred vector's one entry can carry at most
    all of its variance: z_i^2 <= (width - 1) * mean(z^2) = width - 1), then `* scale + bias` per feature."""
    z = math.sqrt(max(width - 1, 1))
    if not norm:
        return jnp.float32(z)
    return jnp.max(z * jnp.abs(norm["scale"].astype(jnp.float32)) + jnp.abs(norm["bias"].astype(jnp.float32)))


def quantize_weight(w: jax.Array, in_axes: int) -> dict:
    """A float weight `[*in, *out]` (`in_axes` leading contracted axes) -> {"w_f8": e4m3 `[*out, *in]`, "scale": f32
    `[]`}: transposed once here, so the GEMM reads it K-major, as cuBLASLt's FP8 kernels take their second operand
    (stored `[K, N]`, XLA would transpose it on every call)."""
    w_f8, scale = quantize(jnp.transpose(w, (*range(in_axes, w.ndim), *range(in_axes))))
    return {"w_f8": w_f8, "scale": scale}


_quantize_weight = jax.jit(quantize_weight, static_argnums=1)


def dequantize(layer: dict, in_axes: int) -> jax.Array:
    """The f32 weight `[*in, *out]` an FP8 layer stands for, `w_f8 * scale` (what its GEMM computes with)."""
    w = layer["w_f8"].astype(jnp.float32) * layer["scale"]  # [*out, *in]
    n_out = w.ndim - in_axes
    return jnp.transpose(w, (*range(n_out, w.ndim), *range(n_out)))


def is_fp8(layer: dict) -> bool:
    return "w_f8" in layer


def quantize_blocks(blocks: list, static: bool = False) -> list:
    """A transformer stack's blocks with every dense weight (`BLOCK_DENSES`) in the FP8 form; biases and norms as
    they are. Layers already in it are left as they are. `static`: the LayerNorm-fed layers (`LN_FED`) get the
    static activation scale of their norm's bound (`x_scale`, the power of two `pow2_scale` gives it); otherwise
    any such scale is dropped (every activation scaled on the call)."""
    out = []
    for block in quantize_block_denses(blocks, BLOCK_DENSES, is_fp8, _quantize_weight):
        for sub, name, norm in LN_FED:
            layer = {k: v for k, v in block[sub][name].items() if k != "x_scale"}
            if static:
                width = layer["w_f8"].shape[-1]  # in_axes = 1: the stored weight is [*out, K]
                layer["x_scale"] = pow2_scale(layer_norm_bound(block.get(norm, {}), width))
            block[sub][name] = layer
        out.append(block)
    return out


def is_static(layer: dict) -> bool:
    """Whether an FP8 layer's activation scale is static (made at serve time) rather than taken on every call."""
    return "x_scale" in layer


def dense(layer: dict, x: jax.Array, in_axes: int = 1) -> jax.Array:
    """`x [..., K]` through an FP8 layer (weight `[*in, *out]`, stored `[*out, *in]`; K = prod(in), `in_axes` axes in)
    -> `[..., *out]` in the dtype of `x`, plus the layer's bias: one FP8 GEMM on the GPU."""
    dtype, w_f8 = x.dtype, layer["w_f8"]
    out, k = w_f8.shape[:w_f8.ndim - in_axes], math.prod(w_f8.shape[w_f8.ndim - in_axes:])
    if is_static(layer):  # a LayerNorm's output: its bound's scale, no reduction on the call
        x_scale = layer["x_scale"]
        x_f8 = to_e4m3(x.reshape(-1, k), x_scale)  # [M, K]
    else:
        x_f8, x_scale = quantize(x.reshape(-1, k))
    # the dot of the e4m3 operands themselves (one FP8 GEMM on Hopper), then both scales on its output: exact, the
    # scales being powers of two
    y = jax.lax.dot_general(x_f8, w_f8.reshape(-1, k), (((1,), (1,)), ((), ())), preferred_element_type=dtype)  # [M, N]
    y = y * (x_scale * layer["scale"]).astype(dtype)
    y = y.reshape(*x.shape[:-1], *out)
    return y + layer["b"].astype(dtype) if "b" in layer else y
