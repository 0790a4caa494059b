"""Grounding co-training: batches of rendered scenes for the privileged probe, beside the demo batches.

A slow stream trained only on a few hundred demos memorizes their layouts: the probe reads the object pose
to ~1 cm on training scenes and not at all on new ones (docs/results.md, "perception rung"). Real VLAs
start from a VLM pretrained on far more images than any robot dataset, and keep co-training on such data
while they learn to act. The stand-in here: reset scenes (`envs_mjx.scenes`, one render each, ~100x cheaper
than a demo) labelled with the simulator's target pose. Each training step adds `grounding_batch` of them;
the loss adds `cfg.aux_privileged` times the probe's error on them (`atvla_jax.policy.loss`, the slow stream
and probe only: no actions are asked of a scene).

Batch layout (host, numpy): `batch["grounding"] = {"slow": {"images": uint8 [G, 3, H, W, 3],
"instruction": int32 [G, L]}, "target": float32 [G, P]}`, the target normalized with the run's
privileged stats.
"""
from __future__ import annotations

import numpy as np

from train.normalization import NormStats, normalize


def sample_frames(frames: dict, rng: np.random.Generator, n: int, mean, std) -> dict:
    """`n` frames drawn uniformly from a flat frame dict (images uint8 `[M, 3, H, W, 3]`, instruction `[M, L]`,
    privileged `[M, P]`): `{"slow": {"images" (uint8), "instruction"}, "target"}`, the target normalized."""
    i = rng.integers(frames["privileged"].shape[0], size=n)
    return {"slow": {"images": frames["images"][i], "instruction": frames["instruction"][i].astype(np.int32)},
            "target": normalize(frames["privileged"][i], mean, std).astype(np.float32)}


class GroundingSource:
    """The scenes of `root` (python -m envs_mjx.scenes) for `tasks`, sampled uniformly."""

    def __init__(self, root: str, tasks, image_size: int):
        from envs_mjx.scenes import load_scenes
        self.root = root
        self.data = load_scenes(root, tasks)
        got = self.data["images"].shape[2]
        if got != image_size:
            raise ValueError(f"scenes {root} are {got} px; the model reads {image_size} px (render them with "
                             f"--image-size {image_size})")
        self.num_scenes = int(self.data["privileged"].shape[0])

    def sample(self, rng: np.random.Generator, n: int, stats: NormStats) -> dict:
        if stats.privileged_mean is None:
            raise ValueError("grounding co-training needs privileged normalization stats (a run with the probe)")
        return sample_frames(self.data, rng, n, stats.privileged_mean, stats.privileged_std)
