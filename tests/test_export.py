"""train.export: a params-only checkpoint (the shipped format) that loads, matches its hash and acts."""
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from train import checkpoint, export, policy, sharding
from train.config import TrainConfig
from train.dataset import DemoDataset
from train.synthetic import write_synthetic_shards
from train.trainer import load_policy, train_stage

sys.path.insert(0, os.path.dirname(__file__))
from tiny import TINY  # noqa: E402


@pytest.fixture(scope="module")
def stage(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    demos = write_synthetic_shards(str(root / "demos"), episodes=3, horizon=12, image_size=16)
    cfg = policy.make_config("sim_small", "Ex0", **TINY)
    ds = DemoDataset(demos, tactile_format=None, relative_chunk=cfg.chunk)
    out = str(root / "stage")
    train_stage(out, cfg, TrainConfig(steps=2, batch_size=4, log_every=1, ema_decay=0.9), ds, sharding.make_mesh(1),
                progress=False)
    return demos, out


def test_export_keeps_only_the_acting_weights_and_loads(stage, tmp_path):
    demos, src = stage
    out = str(tmp_path / "ckpt_export")
    path = export.export(src, out, demos)
    arrays, meta = checkpoint.load_flat(path)  # verifies the sha256
    assert arrays and all(k.startswith("params/") for k in arrays)
    full, _ = checkpoint.load_flat(checkpoint.latest(os.path.join(src, "ckpt")))
    assert os.path.getsize(os.path.join(path, "arrays.npz")) < 0.5 * sum(v.nbytes for v in full.values())
    info = json.load(open(os.path.join(out, "export.json")))
    assert info["weights"] == "ema" and info["arrays_sha256"] == meta["sha256"]
    assert info["demos_manifest_sha256"] == export.file_sha256(os.path.join(demos, "manifest.json"))
    lp, trained = load_policy(out), load_policy(src)
    assert lp.weights == "params" and lp.stats.relative_actions
    for k, v in checkpoint.flatten(trained.params).items():  # the EMA, exported as the params
        np.testing.assert_array_equal(np.asarray(checkpoint.flatten(lp.params)[k]), np.asarray(v), err_msg=k)
    cfg = lp.cfg
    obs = {"images": jnp.zeros((2, cfg.n_cameras, cfg.image_size, cfg.image_size, 3)),
           "instruction": jnp.ones((2, 4), jnp.int32), "state": jnp.zeros((2, cfg.state_dim))}
    actions, _ = policy.model.policy_apply(lp.params, obs, jax.random.PRNGKey(0), cfg)
    assert actions.shape == (2, cfg.chunk, cfg.action_dim) and bool(jnp.all(jnp.isfinite(actions)))


def test_export_of_a_corrupt_checkpoint_fails(stage, tmp_path):
    _, src = stage
    out = str(tmp_path / "bad")
    path = export.export(src, out)
    with open(os.path.join(path, "arrays.npz"), "r+b") as f:
        f.seek(100)
        f.write(b"\x00\x01\x02")
    with pytest.raises(checkpoint.CheckpointError, match="corrupt"):
        load_policy(out)
