"""Scripted demos for training, through `envs_mjx.generate.generate` (the function behind its CLI,
`python -m envs_mjx.generate --task NAME|all ...`, which takes one task or all; we need subsets)."""
from __future__ import annotations


def generate(out: str, *, tasks, episodes: int, seed: int, image_size: int, chunk: int = 32,
             progress: bool = True) -> str:
    """Write demo shards + manifest for `tasks` (episodes per task) to `out`; returns `out`."""
    from envs_mjx.generate import generate as envs_generate
    print(f"[demos] {episodes} scripted episodes per task of {', '.join(tasks)} -> {out}", flush=True)
    envs_generate(list(tasks), episodes, seed, out, chunk=min(chunk, episodes), image_size=image_size,
                  progress=progress)
    return out
