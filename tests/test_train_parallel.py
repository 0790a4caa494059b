"""Data parallel: one train step on 1 device and on 4 fake CPU devices gives the same loss and params.

The device count must be fixed before jax initialises, so the comparison runs in a subprocess with
XLA_FLAGS=--xla_force_host_platform_device_count=4; a 1-device mesh in the same process is the baseline.
"""
import os
import subprocess
import sys

import numpy as np

SCRIPT = r"""
import functools, sys
import jax, numpy as np
from train import policy, sharding
from train.checkpoint import flatten
from train.dataset import DemoDataset
from train.optimizer import AdamWConfig, adamw
from train.synthetic import write_synthetic_shards
from train.train_state import TrainState
from train.train_step import make_train_step
sys.path.insert(0, "tests")
from tiny import TINY

assert len(jax.devices()) == 4, jax.devices()
out, tmp = sys.argv[1], sys.argv[2]
cfg = policy.make_config("sim_small", "Ex3", **TINY)
ds = DemoDataset(write_synthetic_shards(tmp, episodes=3, horizon=12, image_size=16), tactile_format="force6d")
batches = [ds.sample(np.random.default_rng(s), 8, cfg.chunk, cfg.dual_stream) for s in range(2)]
params = jax.device_get(policy.init_params(jax.random.PRNGKey(0), cfg))  # host copy: steps donate
opt = adamw(AdamWConfig(lr=1e-2, warmup_steps=1, total_steps=10))
res = {f"p0/{k}": v for k, v in flatten(params).items()}
for n in (1, 4):
    mesh = sharding.make_mesh(n)
    state = sharding.put_replicated(TrainState.create(params, opt, jax.random.PRNGKey(1)), mesh)
    step = make_train_step(functools.partial(policy.loss, cfg=cfg), opt, mesh)
    losses = []
    for b in batches:
        b = sharding.put_batch(b, mesh)
        assert len(b["actions"].sharding.device_set) == n
        assert b["actions"].addressable_shards[0].data.shape[0] == 8 // n
        state, m = step(state, b)
        losses.append(float(m["loss"]))
    leaf = jax.tree.leaves(state.params)[0]
    assert len(leaf.sharding.device_set) == n and leaf.sharding.is_fully_replicated
    res[f"loss_{n}"] = np.array(losses)
    for k, v in flatten(jax.device_get(state.params)).items():
        res[f"p{n}/{k}"] = v
np.savez(out, **res)
"""


def test_one_vs_four_fake_devices_same_loss_and_params(tmp_path):
    out = str(tmp_path / "res.npz")
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4", "JAX_PLATFORMS": "cpu"}
    root = os.path.join(os.path.dirname(__file__), "..")
    proc = subprocess.run([sys.executable, "-c", SCRIPT, out, str(tmp_path / "demos")], cwd=root, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = np.load(out)
    np.testing.assert_allclose(r["loss_1"], r["loss_4"], rtol=1e-5, atol=1e-6)
    assert r["loss_1"][0] != r["loss_1"][1]  # two different steps, not one value repeated
    keys = [k[3:] for k in r.files if k.startswith("p1/")]
    assert len(keys) > 10
    # Adam divides by sqrt(v): near-zero gradient entries turn f32 reduction-order noise into visible
    # update differences, so params agree to 1% of one step's lr (1e-2), not to machine epsilon
    for k in keys:
        np.testing.assert_allclose(r["p1/" + k], r["p4/" + k], rtol=1e-4, atol=1e-4, err_msg=k)
    # the steps really trained: params moved away from init (two steps of lr 1e-2: Adam moves each updated
    # entry by about the lr), so the 1-vs-4 comparison above compares trained params, not two copies of init
    moved = {k: float(np.abs(r["p1/" + k] - r["p0/" + k]).max()) for k in keys}
    assert max(moved.values()) > 5e-3, moved
    assert sum(v > 1e-4 for v in moved.values()) > len(keys) // 2, moved
