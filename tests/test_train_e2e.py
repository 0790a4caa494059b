"""End to end at tiny scale: `python -m train.main` pretrain -> fine-tune -> closed-loop eval in MJX
completes and writes its sub-stage table (demos: a synthetic set in the shard format, so the test
does not pay for compiling the scripted controllers; the real demos are the default run's job)."""
import json
import os
import sys

import numpy as np
import pytest

from train import checkpoint
from train import main as cli
from train.trainer import load_policy
from train.metrics import read_jsonl
from train.synthetic import write_synthetic_shards

sys.path.insert(0, os.path.dirname(__file__))
from tiny import TINY  # noqa: E402


def test_tiny_run_writes_its_table(tmp_path, capsys):
    demos = write_synthetic_shards(str(tmp_path / "demos"), tasks=("pick_place", "stamp"), episodes=2,
                                   horizon=10, image_size=16)
    run = str(tmp_path / "run")
    overrides = [f"{k}={v}" for k, v in TINY.items()]
    rc = cli.main(["--from-scratch", "--run", run, "--demos", demos, "--tasks", "pick_place", "stamp", "--pretrain-steps", "2",
                   "--finetune-steps", "2", "--batch", "4", "--eval-tasks", "pick_place", "--episodes", "3",
                   "--eval-batch", "4", "--horizon", "3", "--models", "finetune_Ex3", "--no-progress",
                   "--compile-cache", "", "--set", *overrides])
    assert rc == 0
    for stage in ("pretrain", "finetune_Ex3"):
        logged = read_jsonl(os.path.join(run, stage, "metrics.jsonl"))
        rows = [r for r in logged if "loss" in r]
        assert [r["step"] for r in rows] == [0, 1] and all(r["loss"] > 0 for r in rows)
        swaps = [r for r in logged if "swap_image_mm" in r]  # the image-swap test at the (final) checkpoint
        assert [r["step"] for r in swaps] == [1] and all(np.isfinite(v) for v in swaps[0].values())
        assert os.path.exists(os.path.join(run, stage, "ckpt", "step_0000002", "arrays.npz"))
    result = json.load(open(os.path.join(run, "eval", "eval.json")))
    (ev,) = result["evals"]
    assert ev["variant"] == "Ex3" and ev["train_steps"] == 2
    modes = ev["tasks"]["pick_place"]
    assert set(modes) == {"with", "zeros", "dropout"}
    for summary in modes.values():
        names = [s["name"] for s in summary["stages"]]
        assert names == ["grasp", "place"]
        for s in summary["stages"]:
            lo, hi = s["ci95"]
            assert s["episodes"] == 3 and 0 <= lo <= s["rate"] <= hi <= 1
        assert 0 <= summary["gate_on"] <= 1 and summary["slow_calls"] > 0
    md = open(os.path.join(run, "eval", "eval.md")).read()
    assert "| finetune_Ex3 (Ex3+state) | zeros |" in md and "grasp ->" in md  # the recipe's contact query
    assert "### pick_place" in capsys.readouterr().out
    # fine-tune init: pretrained weights copied, new tactile/gate params fresh, frozen slow stream unchanged,
    # the action expert trained on from the pretrained values, the pretrained normalization stats reused
    pre, ft = load_policy(os.path.join(run, "pretrain")), load_policy(os.path.join(run, "finetune_Ex3"))
    p_pre, p_ft = checkpoint.flatten(pre.params), checkpoint.flatten(ft.params)
    assert any(k.startswith("tactile_gate/") for k in p_ft) and not any(k.startswith("tactile_gate/") for k in p_pre)
    for k, v in p_pre.items():
        if k.startswith("slow/"):
            np.testing.assert_array_equal(p_ft[k], v, err_msg=k)
    assert any(not np.allclose(p_pre[k], p_ft[k]) for k in p_pre if k.startswith("expert/"))
    np.testing.assert_array_equal(ft.stats.action_mean, pre.stats.action_mean)
    fresh = json.load(open(os.path.join(run, "finetune_Ex3", "config.json")))["fresh_leaves"]
    assert fresh and all(k.startswith(("tactile_encoder/", "tactile_gate/")) for k in fresh)
    timings = json.load(open(os.path.join(run, "timings.json")))
    assert {"pretrain", "finetune", "eval", "all"} <= set(timings)


def test_per_chunk_step_action_norm_travels_from_pretraining_to_fine_tuning(tmp_path):
    """`pretrain --action-norm chunk_step` writes `[H, 14]` action stats into its checkpoint; a fine-tune from it
    keeps them; a resume of that pretraining with the other norm is refused, and so is a warm start across norms."""
    demos = write_synthetic_shards(str(tmp_path / "demos"), tasks=("pick_place",), episodes=2, horizon=10,
                                   image_size=16)
    run = str(tmp_path / "run")
    common = ["--run", run, "--demos", demos, "--tasks", "pick_place", "--steps", "2", "--batch", "4", "--no-progress",
              "--compile-cache", "", "--set", *[f"{k}={v}" for k, v in TINY.items()]]
    assert cli.main(["pretrain", "--action-norm", "chunk_step", *common]) == 0
    pre = load_policy(os.path.join(run, "pretrain"))
    assert pre.stats.per_step and pre.stats.action_std.shape == (pre.cfg.chunk, 14)
    assert cli.main(["finetune", "--variant", "Ex0", *common]) == 0
    ft = load_policy(os.path.join(run, "finetune_Ex0"))
    np.testing.assert_array_equal(ft.stats.action_std, pre.stats.action_std)
    with pytest.raises(ValueError, match="normalizes its actions per chunk step"):
        cli.main(["pretrain", *common])  # the same run folder, the default per-dimension norm
    with pytest.raises(SystemExit, match="pass --action-norm chunk_step"):
        cli.main(["pretrain", *common, "--run", str(tmp_path / "warm"), "--init", os.path.join(run, "pretrain")])
