"""Export a trained stage as a small, params-only checkpoint (what `checkpoints/<name>/` ships).

    python -m train.export --model RUN/pretrain --out checkpoints/NAME [--demos DIR]

The training checkpoint holds params, AdamW moments and (when trained with `--ema`) the weight EMA: ~4x
the weights. The export keeps only the weights the policy acts with (the EMA when present, as
`load_policy` picks them) under `params/...`, with the same meta.json (model config, normalization stats,
tokenizer, tasks, train config, sha256), plus `export.json`: source, step, which weights, and the sha256 of
the demo manifest it was trained on when `--demos` is given. `load_policy` and `train.main eval --models`
read it like any stage folder; fine-tuning (`--init`) starts from it.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys

from train import checkpoint
from train.trainer import load_policy


def file_sha256(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def export(model: str, out: str, demos: str | None = None) -> str:
    """Write the params-only checkpoint of stage/checkpoint `model` to `out/ckpt/step_N`; returns that path."""
    lp = load_policy(model)
    step = int(lp.meta["step"])
    shutil.rmtree(os.path.join(out, "ckpt"), ignore_errors=True)
    extra = {**lp.meta["extra"], "exported_weights": lp.weights}
    path = checkpoint.save(os.path.join(out, "ckpt"), step, {"params": lp.params}, extra)
    info = {"source": os.path.normpath(model), "step": step, "weights": lp.weights,
            "arrays_sha256": checkpoint.read_meta(path)["sha256"],
            "bytes": os.path.getsize(os.path.join(path, "arrays.npz"))}
    if demos:
        info["demos"] = os.path.normpath(demos)
        info["demos_manifest_sha256"] = file_sha256(os.path.join(demos, "manifest.json"))
    with open(os.path.join(out, "export.json"), "w") as f:
        json.dump(info, f, indent=1)
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="stage folder or checkpoint to export")
    p.add_argument("--out", required=True, help="folder of the exported checkpoint, e.g. checkpoints/NAME")
    p.add_argument("--demos", default=None, help="the demo folder it was trained on (its manifest hash is recorded)")
    a = p.parse_args(argv)
    path = export(a.model, a.out, a.demos)
    print(f"[export] {a.model} -> {path} ({os.path.getsize(os.path.join(path, 'arrays.npz')) / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
