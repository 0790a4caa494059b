"""The pretrained checkpoint the repo ships (checkpoints/vanilla_sim_small): it loads, its hashes match, its
config and stats are the recipe's, and it acts (finite actions of the right shape, moved by the images)."""
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from train import checkpoint, policy
from train.main import SHIPPED
from train.trainer import load_policy

ROOT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), SHIPPED)


def test_shipped_checkpoint_loads_hash_matches_and_acts():
    path = checkpoint.latest(os.path.join(ROOT, "ckpt"))
    assert path is not None, f"no checkpoint under {ROOT}"
    arrays, meta = checkpoint.load_flat(path)  # raises if arrays.npz does not hash to meta.json's sha256
    info = json.load(open(os.path.join(ROOT, "export.json")))
    assert info["arrays_sha256"] == meta["sha256"] and info["step"] == meta["step"]
    assert all(k.startswith("params/") for k in arrays)
    assert os.path.getsize(os.path.join(path, "arrays.npz")) <= 16 * 2**20
    lp = load_policy(ROOT)
    cfg = lp.cfg
    assert cfg.variant == "Ex0" and lp.stats.relative_actions
    # the model config is what the checkpoint is; how it was computed is recorded apart (config.Compute)
    assert "dtype" not in meta["extra"]["model_config"] and meta["extra"]["compute"]["dtype"] == "float32"
    assert lp.compute == policy.Compute() and "dtype" not in policy.config_to_json(cfg)
    # the recipe's probe, gate and pixels, trained on all six tasks with grounding scenes
    assert cfg.aux_privileged > 0 and cfg.cross_gate_open and cfg.image_norm == "standard"
    assert meta["extra"]["train_config"]["grounding_batch"] > 0 and meta["extra"]["train_config"]["ema_decay"] > 0
    assert all(np.all(np.isfinite(np.asarray(v))) for v in jax.tree.leaves(lp.params))
    r = np.random.default_rng(0)
    s = cfg.image_size
    obs = {"images": jnp.asarray(r.random((2, cfg.n_cameras, s, s, 3)) * 0.6, jnp.float32),
           "instruction": jnp.asarray(r.integers(3, 200, (2, cfg.max_text_tokens)), jnp.int32),
           "state": jnp.zeros((2, cfg.state_dim), jnp.float32)}
    a, _ = policy.model.policy_apply(lp.params, obs, jax.random.PRNGKey(0), cfg)
    assert a.shape == (2, cfg.chunk, cfg.action_dim) and bool(jnp.all(jnp.isfinite(a)))
    b, _ = policy.model.policy_apply(lp.params, {**obs, "images": obs["images"][::-1]}, jax.random.PRNGKey(0), cfg)
    assert float(jnp.max(jnp.abs(a - b))) > 1e-3  # it reads its cameras
    # served in bf16 (train.main eval --compute dtype=bfloat16): bf16 weights, so its matmuls run in bf16, and the
    # same actions to bf16's rounding
    from train.closed_loop import with_compute
    half = with_compute(lp, ["dtype=bfloat16"])
    assert {x.dtype for x in jax.tree.leaves(half.params) if jnp.issubdtype(x.dtype, jnp.floating)} == {jnp.dtype(jnp.bfloat16)}
    c, _ = policy.model.policy_apply(half.params, obs, jax.random.PRNGKey(0), cfg, compute=half.compute)
    assert c.dtype == jnp.float32 and 0 < float(jnp.max(jnp.abs(a - c))) < 0.5 * float(jnp.max(jnp.abs(a - b)))
