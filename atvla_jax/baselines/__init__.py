"""The paper's two tactile baselines (Table 1), built from their papers' descriptions on AT-VLA's building blocks.

Each module has the interface of `atvla_jax.policy` (`init`, `slow_stream`, `fast_stream`, `loss`), so training,
checkpoints and closed-loop evaluation run them unchanged (`train.policy.model_of` picks the module by
`cfg.variant`, `config.BASELINES`):
  vtla  visuo-tactile images as extra tokens of the slow stream (the VLM), no gate, no dual stream;
  rdp   PCA-reduced marker2d conditions a fast flow decoder on the slow latent, always, trained dual-stream.
Both are trained and evaluated the way the paper did: on the contact phase only, from the grasped configuration
(`train/contact_phase.py`).
"""
from atvla_jax.baselines import rdp, vtla

MODULES = {"VTLA": vtla, "RDP": rdp}


def module(variant: str):
    """The module computing the baseline `variant` ("VTLA" or "RDP")."""
    if variant not in MODULES:
        raise ValueError(f"variant {variant!r} is not a baseline; expected one of {sorted(MODULES)}")
    return MODULES[variant]
