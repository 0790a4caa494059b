"""The params a serving `Compute` reads, made once from a checkpoint's params (checkpoints never hold them).

    params = policy.cast_params(checkpoint_params, jnp.bfloat16)       # first: int8 scales then stay f32
    params = serving_params(params, compute)                          # once, at serve time
    actions, gate_prob = policy.fast_stream(params, cache, obs, key, cfg, compute=compute)

- `Compute.fuse_expert`: the blocks' adaLN offsets `[9, D]` leave the blocks, stacked as
  `expert["block_modulation"] [L, 9, D]` (`action_expert.layer_modulation` adds them to every flow time's
  shared modulation in one op per call);
- `Compute(expert_weights="int8")`: every block's dense weight as int8 with per-output-channel scales
  (`quantize.quantize_blocks`);
- `Compute(slow_gemm="fp8")`: every dense weight of the slow stream's transformer blocks (vision tower and backbone)
  as e4m3 with a per-tensor scale (`fp8.quantize_blocks`); `"fp8_static"`: the same, and the LayerNorm-fed layers
  (q/k/v, fc1) carry their activation's static scale (`x_scale`, from their norm's bound); `"fp8_bounded"`: all four
  dense layers of every block carry one (o's and fc2's from the bound the weights put on their inputs,
  `fp8.block_input_bounds`). Which layers carry `x_scale` tells the three FP8 forms apart (`slow_block_form`).

Only `params["expert"]` and, for `slow_gemm`, `params["slow"]` change; the other options of `Compute` read the
checkpoint's params as they are. The transform is idempotent, and `check_form` (called when the expert is traced)
and `check_slow_form` (when the slow stream is) name a mismatch.
"""
from __future__ import annotations

from collections import Counter

import jax.numpy as jnp

from atvla_jax import fp8
from atvla_jax.config import Compute
from atvla_jax.quantize import BLOCK_DENSES, is_quantized, quantize_blocks

# Compute.slow_gemm -> the form of the slow blocks' params it reads, in words
SLOW_FORMS = {"native": "float", "fp8": "FP8, dynamic activation scales",
              "fp8_static": "FP8, static activation scales of q/k/v and fc1",
              "fp8_bounded": "FP8, static activation scales of all four dense layers"}


def fuse_expert(expert: dict) -> dict:
    """The expert's params with the blocks' adaLN offsets stacked into `block_modulation [L, 9, D]`."""
    if "block_modulation" in expert:
        return expert
    blocks = [{k: v for k, v in block.items() if k != "modulation"} for block in expert["blocks"]]
    stacked = jnp.stack([block["modulation"] for block in expert["blocks"]])
    return {**expert, "blocks": blocks, "block_modulation": stacked}


def fp8_slow(slow: dict, form: str = "fp8") -> dict:
    """The slow stream's params with its transformer blocks' dense weights (vision tower and backbone) in the FP8
    form `form` (a `Compute.slow_gemm`: which layers carry static activation scales, `fp8.quantize_blocks`)."""
    vision = dict(slow["vision"])
    if "vit" in vision:
        vision["vit"] = fp8.quantize_blocks(vision["vit"], form)
    return {**slow, "vision": vision, "backbone": fp8.quantize_blocks(slow["backbone"], form)}


def serving_params(params: dict, compute: Compute) -> dict:
    """`params` (a checkpoint's, or already in a serving form) in the form `compute` reads."""
    expert = params["expert"]
    if compute.fuse_expert:
        expert = fuse_expert(expert)
    if compute.expert_weights == "int8":
        expert = quantize_blocks(expert)
    params = {**params, "expert": expert}
    if compute.slow_gemm != "native":
        params["slow"] = fp8_slow(params["slow"], compute.slow_gemm)
    return params


def check_form(expert: dict, compute: Compute) -> None:
    """Raise unless the expert's params are in the form `compute` reads (fused or not, int8 or float)."""
    fused = "block_modulation" in expert
    block = expert["blocks"][0] if expert["blocks"] else None
    int8 = block is not None and is_quantized(block[BLOCK_DENSES[0][0]][BLOCK_DENSES[0][1]])
    if fused != compute.fuse_expert or int8 != (compute.expert_weights == "int8"):
        raise ValueError(f"the expert's params are {'fused' if fused else 'unfused'} and {'int8' if int8 else 'float'}; "
                         f"compute asks for fuse_expert={compute.fuse_expert}, expert_weights="
                         f"{compute.expert_weights!r}: make its params with serving_params.serving_params(params, "
                         "compute)")


def slow_block_form(block: dict) -> str | None:
    """The `Compute.slow_gemm` whose form a slow transformer block's params are in (None: none of them)."""
    if not fp8.is_fp8(block["attn"]["qkv"]):
        return "native"
    static = fp8.static_layers(block)
    return next((form for form, layers in fp8.STATIC_LAYERS.items() if layers == static), None)


def check_slow_form(slow: dict, compute: Compute) -> None:
    """Raise unless the slow stream's transformer blocks are in the form `compute.slow_gemm` reads (`SLOW_FORMS`),
    naming the forms they are in."""
    blocks = slow["backbone"] + slow["vision"].get("vit", [])
    found = Counter(slow_block_form(block) for block in blocks)
    wrong = sum(n for form, n in found.items() if form != compute.slow_gemm)
    if wrong:
        forms = ", ".join(f"{n} in that of slow_gemm={form!r} ({SLOW_FORMS[form]})" if form
                          else f"{n} in no form serving_params makes" for form, n in found.items()
                          if form != compute.slow_gemm)
        raise ValueError(f"{wrong} of the slow stream's {len(blocks)} transformer blocks are not in the form "
                         f"slow_gemm={compute.slow_gemm!r} reads ({SLOW_FORMS[compute.slow_gemm]}) but {forms}: make "
                         "its params with serving_params.serving_params(params, compute)")
