"""FP8 GEMMs for the slow stream's dense layers (a serving option, `Compute(slow_gemm="fp8")`, issue 16).

Every dense layer of the slow stream's transformer blocks (vision tower and backbone: the fused q/k/v projection,
the output projection, the MLP's two layers; `BLOCK_DENSES`) computes `x @ w` from e4m3 values
(`jnp.float8_e4m3fn`, 3 mantissa bits, largest 448), each tensor with one f32 scale:

- the weight `w [*in, *out]` once, at serve time (`quantize_blocks`, from `serving_params`): `w ~ w_f8 * scale`;
- the activation `x [..., K]` on every call (dynamic, `"fp8"`): its scale from max |x| over the whole tensor, in f32;
  or a static scale made once at serve time from a true bound of the layer's input (`block_input_bounds`), no
  reduction per call (`STATIC_LAYERS` says which layers have one in each form):
  - `"fp8_static"`: the layers a LayerNorm feeds (q/k/v and fc1, `LN_FED`), from the bound on that LayerNorm's output
    (`layer_norm_bound`);
  - `"fp8_bounded"`: all four; the output projection's input is a convex combination (softmax weights) of value rows,
    so bounded by the largest |v| the q/k/v GEMM can give, and fc2's is gelu(h) with |gelu(h)| <= |h|, bounded by the
    largest |h| fc1 can give (`dense_bounds`, from the dequantized weights the GEMMs compute with);
- the product as a dot of the e4m3 operands themselves, `dot(x_f8, w_f8) * (x_scale * w_scale)` on 2-D operands, its
  output in the compute dtype: the direct FP8 GEMM that Flax's FP8 guide recommends now that XLA's pattern-matched
  form (the dequantize-then-dot, `dot(convert(x_f8) * x_scale, convert(w_f8) * w_scale)`) is deprecated. That first
  form was measured on an H200 (JAX 0.11.2, 2026-12-24): XLA did not rewrite it into `__cublas$lt$matmul$f8`; it
  dequantized every weight into a bf16 copy on every call (slow stream 14.3 ms against 9.2 ms native). Off the GPU
  (CPU) XLA converts the operands and runs the same sum of products: the tests there check the GPU's numbers up to
  accumulation order.

Scales are powers of two (the smallest with max |x| / scale <= 448): scaling and unscaling are then exact in any
dtype, bf16 included, and the only error is e4m3's rounding (at most 2^-4 relative, half a step of its mantissa).
A static scale's bound holds in exact arithmetic, so no value is ever clipped there; the compute dtype's rounding of
the activations (bf16: a LayerNorm output, a softmax-weighted sum, a GELU) can pass it by a rounding step, which
`to_e4m3`'s clip absorbs.
In params a layer in this form is `{"w_f8": e4m3 [*out, *in] (the weight transposed), "scale": f32 [], "b": ...}`
instead of `{"w": [*in, *out], "b": ...}`, with `"x_scale": f32 []` added where its activation's scale is static:
which layers carry one tells the forms apart (`static_layers`).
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
# slow_gemm form -> the (sub-layer, dense layer) of each block whose activation scale is static (`x_scale`)
STATIC_LAYERS = {"fp8": (), "fp8_static": tuple((sub, name) for sub, name, _ in LN_FED),
                 "fp8_bounded": tuple((sub, name) for sub, name, _ in BLOCK_DENSES)}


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


def layer_norm_bounds(norm: dict, width: int) -> jax.Array:
    """The largest |y_i| that `layers.layer_norm(norm, x)` over `width` features can return, for any `x`, per
    feature (f32 `[width]`): its normalized values are at most sqrt(width - 1) in magnitude (a centred vector's one
    entry can carry at most all of its variance: z_i^2 <= (width - 1) * mean(z^2) = width - 1), then
    `* scale_i + bias_i`."""
    z = math.sqrt(max(width - 1, 1))
    if not norm:
        return jnp.full((width,), z, jnp.float32)
    return z * jnp.abs(norm["scale"].astype(jnp.float32)) + jnp.abs(norm["bias"].astype(jnp.float32))


def layer_norm_bound(norm: dict, width: int) -> jax.Array:
    """The largest |y| that `layers.layer_norm(norm, x)` over `width` features can return, for any `x` (f32 `[]`):
    the largest of `layer_norm_bounds`."""
    return jnp.max(layer_norm_bounds(norm, width))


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


def dense_bounds(layer: dict, bound: jax.Array, in_axes: int = 1) -> jax.Array:
    """The largest |y| per output (f32 `[*out]`) that `dense(layer, x)` can give, in exact arithmetic, for any input
    with |x| <= bound (`[*in]`, per feature) under that bound's static scale (`pow2_scale(max bound)`): the GEMM reads
    e4m3 values of x, each at most bound's own e4m3 rounding in magnitude (rounding to nearest is monotone), times |w|
    of the dequantized weight (what it computes with, not the checkpoint's), plus |b|."""
    x_scale = pow2_scale(jnp.max(bound))
    x = to_e4m3(bound, x_scale).astype(jnp.float32) * x_scale
    y = jnp.tensordot(x, jnp.abs(dequantize(layer, in_axes)), in_axes)
    return y + jnp.abs(layer["b"].astype(jnp.float32)) if "b" in layer else y


def block_input_bounds(block: dict) -> dict:
    """(sub-layer, dense layer) -> the largest |x_i| (f32 `[K]`) of that layer's input, for any input of the block,
    of an FP8 block (weights in this form; exact arithmetic):

    - q/k/v and fc1 (`LN_FED`): their LayerNorm's `layer_norm_bounds`;
    - o: the attention output, per query head a convex combination (softmax weights) of the value rows of its KV
      head, so at most the largest |v| the q/k/v GEMM can give (`dense_bounds`), laid out as o reads it (`attention.
      attend`: `[Hq, Dh]`, query head h of KV head h // (Hq / Hkv));
    - fc2: gelu(h) of fc1's output h, and |gelu(h)| <= |h| (exact and tanh forms: h times a factor in (0, 1)), so at
      most the largest |h| of fc1 (`dense_bounds`).
    """
    from atvla_jax.attention import split_qkv  # attention imports this module

    attn = block["attn"]
    width = attn["qkv"]["w_f8"].shape[-1]  # stored [*out, K]
    bounds = {(sub, name): layer_norm_bounds(block.get(norm, {}), width) for sub, name, norm in LN_FED}
    heads, fused = attn["o"]["w_f8"].shape[1], attn["qkv"]["w_f8"].shape[0]  # o stored [M, Hq, Dh], qkv [J, Dh, M]
    kv_heads = (fused - heads) // 2
    qkv = dense_bounds(attn["qkv"], bounds["attn", "qkv"])  # [Hq + 2 Hkv, Dh]
    v = split_qkv(qkv[None, None], kv_heads)[2][0, 0]  # [Hkv, Dh]
    bounds["attn", "o"] = jnp.repeat(v, heads // kv_heads, axis=0).reshape(-1)  # [Hq * Dh]
    bounds["mlp", "fc2"] = dense_bounds(block["mlp"]["fc1"], bounds["mlp", "fc1"])
    return bounds


def quantize_blocks(blocks: list, form: str = "fp8") -> list:
    """A transformer stack's blocks with every dense weight (`BLOCK_DENSES`) in the FP8 form; biases and norms as
    they are. Weights already in it are left as they are. `form` (a `Compute.slow_gemm` other than "native"): the
    layers `STATIC_LAYERS[form]` get the static activation scale of their input's bound (`x_scale`, the power of two
    `pow2_scale` gives the largest of `block_input_bounds`); any other layer's is dropped (scaled on the call)."""
    static = STATIC_LAYERS[form]
    out = []
    for block in quantize_block_denses(blocks, BLOCK_DENSES, is_fp8, _quantize_weight):
        bounds = block_input_bounds(block) if static else {}
        for sub, name, _ in BLOCK_DENSES:
            layer = {k: v for k, v in block[sub][name].items() if k != "x_scale"}
            if (sub, name) in static:
                layer["x_scale"] = pow2_scale(jnp.max(bounds[sub, name]))
            block[sub][name] = layer
        out.append(block)
    return out


def is_static(layer: dict) -> bool:
    """Whether an FP8 layer's activation scale is static (made at serve time) rather than taken on every call."""
    return "x_scale" in layer


def static_layers(block: dict) -> tuple:
    """The (sub-layer, dense layer) of an FP8 block whose activation scale is static, in `BLOCK_DENSES` order (a value
    of `STATIC_LAYERS` for a block in one of its forms)."""
    return tuple((sub, name) for sub, name, _ in BLOCK_DENSES if is_static(block[sub][name]))


def dense(layer: dict, x: jax.Array, in_axes: int = 1) -> jax.Array:
    """`x [..., K]` through an FP8 layer (weight `[*in, *out]`, stored `[*out, *in]`; K = prod(in), `in_axes` axes in)
    -> `[..., *out]` in the dtype of `x`, plus the layer's bias: one FP8 GEMM on the GPU."""
    dtype, w_f8 = x.dtype, layer["w_f8"]
    out, k = w_f8.shape[:w_f8.ndim - in_axes], math.prod(w_f8.shape[w_f8.ndim - in_axes:])
    if is_static(layer):  # its input's bound's scale, no reduction on the call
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
