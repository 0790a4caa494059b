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
  (q/k/v, fc1) carry their activation's static scale (`x_scale`).

Only `params["expert"]` and, for `slow_gemm`, `params["slow"]` change; the other options of `Compute` read the
checkpoint's params as they are. The transform is idempotent, and `check_form` (called when the expert is traced)
and `check_slow_form` (when the slow stream is) name a mismatch.
"""
from __future__ import annotations

import jax.numpy as jnp

from atvla_jax import fp8
from atvla_jax.config import Compute
from atvla_jax.quantize import BLOCK_DENSES, is_quantized, quantize_blocks


def fuse_expert(expert: dict) -> dict:
    """The expert's params with the blocks' adaLN offsets stacked into `block_modulation [L, 9, D]`."""
    if "block_modulation" in expert:
        return expert
    blocks = [{k: v for k, v in block.items() if k != "modulation"} for block in expert["blocks"]]
    stacked = jnp.stack([block["modulation"] for block in expert["blocks"]])
    return {**expert, "blocks": blocks, "block_modulation": stacked}


def fp8_slow(slow: dict, static: bool = False) -> dict:
    """The slow stream's params with its transformer blocks' dense weights (vision tower and backbone) in the FP8
    form (`fp8.quantize_blocks`; `static`: with the LayerNorm-fed layers' static activation scales)."""
    vision = dict(slow["vision"])
    if "vit" in vision:
        vision["vit"] = fp8.quantize_blocks(vision["vit"], static)
    return {**slow, "vision": vision, "backbone": fp8.quantize_blocks(slow["backbone"], static)}


def serving_params(params: dict, compute: Compute) -> dict:
    """`params` (a checkpoint's, or already in a serving form) in the form `compute` reads."""
    expert = params["expert"]
    if compute.fuse_expert:
        expert = fuse_expert(expert)
    if compute.expert_weights == "int8":
        expert = quantize_blocks(expert)
    params = {**params, "expert": expert}
    if compute.slow_gemm != "native":
        params["slow"] = fp8_slow(params["slow"], static=compute.slow_gemm == "fp8_static")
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


def check_slow_form(slow: dict, compute: Compute) -> None:
    """Raise unless the slow stream's transformer blocks are in the form `compute.slow_gemm` reads (float, FP8, or
    FP8 with static activation scales)."""
    blocks = slow["backbone"] + slow["vision"].get("vit", [])
    want, static = compute.slow_gemm != "native", compute.slow_gemm == "fp8_static"
    qkvs = [block["attn"]["qkv"] for block in blocks]
    wrong = sum(fp8.is_fp8(q) != want or (want and fp8.is_static(q) != static) for q in qkvs)
    if wrong:
        form = "float" if not want else "FP8, static activation scales" if static else "FP8, dynamic activation scales"
        raise ValueError(f"{wrong} of the slow stream's {len(blocks)} transformer blocks are not in the form "
                         f"slow_gemm={compute.slow_gemm!r} reads ({form}): make its "
                         "params with serving_params.serving_params(params, compute)")
