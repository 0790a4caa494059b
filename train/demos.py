"""Scripted demos for training: runs `python -m envs_mjx.generate` (its CLI is the contract)."""
from __future__ import annotations

import subprocess
import sys


def generate(out: str, *, tasks, episodes: int, seed: int, image_size: int) -> str:
    """Write demo shards + manifest to `out` (episodes per task); returns `out`."""
    cmd = [sys.executable, "-m", "envs_mjx.generate", "--out", out, "--tasks", *tasks,
           "--episodes", str(episodes), "--seed", str(seed), "--image-size", str(image_size)]
    print("[demos] " + " ".join(cmd[1:]), flush=True)
    subprocess.run(cmd, check=True)
    return out
