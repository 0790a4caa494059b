"""The params a serving `Compute` reads, made once from a checkpoint's params (checkpoints never hold them).

    params = policy.cast_params(checkpoint_params, jnp.bfloat16)       # first: int8 scales then stay f32
    params = serving_params(params, compute)                          # once, at serve time
    actions, gate_prob = policy.fast_stream(params, cache, obs, key, cfg, compute=compute)

- `Compute.fuse_expert`: the blocks' adaLN offsets `[9, D]` leave the blocks, stacked as
  `expert["block_modulation"] [L, 9, D]` (`action_expert.layer_modulation` adds them to every flow time's
  shared modulation in one op per call);
- `Compute(expert_weights="int8")`: every block's dense weight as int8 with per-output-channel scales
  (`quantize.quantize_blocks`).

Only `params["expert"]` changes; the other options of `Compute` read the checkpoint's params as they are. The
transform is idempotent, and `check_form` (called when the expert is traced) names a mismatch.
"""
from __future__ import annotations

import jax.numpy as jnp

from atvla_jax.config import Compute
from atvla_jax.quantize import BLOCK_DENSES, is_quantized, quantize_blocks


def fuse_expert(expert: dict) -> dict:
    """The expert's params with the blocks' adaLN offsets stacked into `block_modulation [L, 9, D]`."""
    if "block_modulation" in expert:
        return expert
    blocks = [{k: v for k, v in block.items() if k != "modulation"} for block in expert["blocks"]]
    stacked = jnp.stack([block["modulation"] for block in expert["blocks"]])
    return {**expert, "blocks": blocks, "block_modulation": stacked}


def serving_params(params: dict, compute: Compute) -> dict:
    """`params` (a checkpoint's, or already in a serving form) in the form `compute` reads."""
    expert = params["expert"]
    if compute.fuse_expert:
        expert = fuse_expert(expert)
    if compute.expert_weights == "int8":
        expert = quantize_blocks(expert)
    return {**params, "expert": expert}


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
