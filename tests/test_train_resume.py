"""Checkpoints in the training stage: save -> restore -> continue equals an uninterrupted run, with the same or
other compute options; a mismatched model config or corrupt checkpoint is refused with a clear error. (Fine-tuning from the
pretrained weights is checked on the end-to-end run's checkpoints, tests/test_train_e2e.py.)"""
import os
import sys

import numpy as np
import pytest

from train import checkpoint, policy, sharding
from train.config import TrainConfig
from train.dataset import DemoDataset
from train.synthetic import write_synthetic_shards
from train.trainer import load_policy, train_stage

sys.path.insert(0, os.path.dirname(__file__))
from tiny import TINY  # noqa: E402


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    return write_synthetic_shards(str(tmp_path_factory.mktemp("demos")), episodes=3, horizon=12, image_size=16)


def _params(run):
    return checkpoint.flatten(load_policy(run).params)


def test_resume_equals_uninterrupted_and_refuses_mismatch(demos, tmp_path):
    cfg = policy.make_config("sim_small", "Ex3", **TINY)
    ds = DemoDataset(demos, tactile_format="force6d")
    mesh = sharding.make_mesh(1)
    tcfg = TrainConfig(steps=4, batch_size=4, lr=1e-2, warmup_steps=1, log_every=1)
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    train_stage(a, cfg, tcfg, ds, mesh, progress=False)
    train_stage(b, cfg, tcfg, ds, mesh, until=2, progress=False)
    assert checkpoint.read_meta(checkpoint.latest(os.path.join(b, "ckpt")))["step"] == 2
    train_stage(b, cfg, tcfg, ds, mesh, progress=False)  # resumes at step 2
    pa, pb = _params(a), _params(b)
    assert pa.keys() == pb.keys()
    for k in pa:
        np.testing.assert_allclose(pa[k], pb[k], rtol=1e-6, atol=1e-7, err_msg=k)
    first = _params_at(b, 2)
    assert any(not np.allclose(first[k], pb[k]) for k in pb)  # steps 3-4 really ran after the resume

    # how the model is computed is no part of the checkpoint: a run resumes with other compute options
    c = str(tmp_path / "c")
    train_stage(c, cfg, tcfg, ds, mesh, until=2, progress=False)
    other_compute = policy.Compute(unroll_steps=True, expert_attention="dot_product")
    train_stage(c, cfg, tcfg, ds, mesh, progress=False, compute=other_compute)
    resumed = load_policy(c)
    assert resumed.meta["step"] == 4 and resumed.compute == other_compute
    for k, v in checkpoint.flatten(resumed.params).items():
        np.testing.assert_allclose(v, pa[k], rtol=1e-4, atol=1e-4, err_msg=k)  # the same run, other kernels

    # the same folder with another model config is refused, naming the field
    other = policy.make_config("sim_small", "Ex3", **{**TINY, "expert_width": 48})
    with pytest.raises(checkpoint.CheckpointError, match="expert_width"):
        train_stage(b, other, tcfg, ds, mesh, progress=False)
    # ... and so is resuming it in the other action space (train.action_space)
    relative = DemoDataset(demos, tactile_format="force6d", relative_chunk=cfg.chunk)
    with pytest.raises(ValueError, match="absolute actions"):
        train_stage(b, cfg, tcfg, relative, mesh, progress=False)
    # a corrupt latest checkpoint is refused too
    last = checkpoint.latest(os.path.join(b, "ckpt"))
    with open(os.path.join(last, "arrays.npz"), "r+b") as f:
        f.seek(100)
        f.write(b"\x00" * 64)
    with pytest.raises(checkpoint.CheckpointError, match="corrupt"):
        train_stage(b, cfg, tcfg, ds, mesh, progress=False)


def _params_at(run, step):
    arrays, _ = checkpoint.load_flat(os.path.join(run, "ckpt", f"step_{step:07d}"))
    return {k[len("params/"):]: v for k, v in arrays.items() if k.startswith("params/")}
