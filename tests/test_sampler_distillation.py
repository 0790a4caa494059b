"""Few-step sampler distillation (issue 16): the student that is the teacher at the teacher's steps has zero loss,
the loss's gradients are finite and reach the student's expert, and `train.distill` trains the expert alone,
lowers the student's error against the teacher and records the few steps it is to be served with."""
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atvla_jax.sampler_distillation import distill_loss
from train import checkpoint, policy, sharding
from train.config import TrainConfig
from train.dataset import DemoDataset, to_model_batch
from train.distill import distill
from train.synthetic import write_synthetic_shards
from train.trainer import load_policy, train_stage

sys.path.insert(0, os.path.dirname(__file__))
from tiny import TINY  # noqa: E402


@pytest.fixture(scope="module")
def teacher(tmp_path_factory):
    """A tiny Ex0 checkpoint trained a few steps on synthetic demos: (demos, teacher folder)."""
    demos = write_synthetic_shards(str(tmp_path_factory.mktemp("demos")), episodes=3, horizon=12, image_size=16)
    cfg = policy.make_config("sim_small", "Ex0", **TINY)
    out = str(tmp_path_factory.mktemp("teacher"))
    train_stage(out, cfg, TrainConfig(steps=3, batch_size=4, lr=1e-2, warmup_steps=1, log_every=1),
                DemoDataset(demos), sharding.make_mesh(1), progress=False)
    return demos, out


def _batch(demos, lp, n=4):
    ds = DemoDataset(demos)
    return to_model_batch(jax.tree.map(jnp.asarray, ds.sample(np.random.default_rng(0), n, lp.cfg.chunk, False,
                                                              lp.stats)))


def test_the_teacher_as_its_own_student_at_its_steps_has_zero_loss(teacher):
    demos, path = teacher
    lp = load_policy(path)
    loss, metrics = distill_loss(lp.params, lp.params["expert"], _batch(demos, lp), jax.random.key(0), lp.cfg,
                                 student_steps=lp.cfg.flow_steps)
    assert float(loss) == 0.0 and float(metrics["distill_max_abs"]) == 0.0
    one, _ = distill_loss(lp.params, lp.params["expert"], _batch(demos, lp), jax.random.key(0), lp.cfg,
                          student_steps=1)
    assert float(one) > 0  # one Euler step is another sampler: the loss can see the difference
    with pytest.raises(ValueError, match="student_steps"):
        distill_loss(lp.params, lp.params["expert"], _batch(demos, lp), jax.random.key(0), lp.cfg, student_steps=0)


def test_distill_loss_gradients_are_finite_and_reach_the_student_expert(teacher):
    demos, path = teacher
    lp = load_policy(path)
    batch = _batch(demos, lp)
    grads = jax.jit(jax.grad(lambda p, t, b: distill_loss(p, t, b, jax.random.key(0), lp.cfg, student_steps=2)[0]))(
        lp.params, lp.params["expert"], batch)  # jitted: one compile, not an eager dispatch per op
    flat = checkpoint.flatten(grads)
    assert all(np.isfinite(np.asarray(g)).all() for g in flat.values())
    assert sum(float(np.abs(np.asarray(g)).sum()) for k, g in flat.items() if k.startswith("expert/")) > 0


def test_train_distill_trains_the_expert_alone_and_records_its_sampler(teacher, tmp_path):
    demos, path = teacher
    out = distill(path, [demos], str(tmp_path / "student"), student_steps=1, steps=30, batch=4, lr=3e-3,
                  progress=False)
    t, s = load_policy(path), load_policy(out)
    assert s.compute.euler_steps == 1 and s.meta["extra"]["distillation"]["teacher_steps"] == t.cfg.flow_steps
    ft, fs = checkpoint.flatten(t.params), checkpoint.flatten(s.params)
    assert any(not np.array_equal(fs[k], ft[k]) for k in fs if k.startswith("expert/"))
    for k in fs:
        if not k.startswith("expert/"):
            np.testing.assert_array_equal(fs[k], ft[k], err_msg=k)  # slow stream and encoders stay the teacher's
    rows = [json.loads(line) for line in open(os.path.join(out, "metrics.jsonl"))]
    losses = [r["distill_loss"] for r in rows if "distill_loss" in r]
    assert losses[-1] < 0.5 * losses[0]
    with pytest.raises(ValueError, match="fewer than"):
        distill(path, [demos], str(tmp_path / "bad"), student_steps=t.cfg.flow_steps, steps=2, batch=4,
                progress=False)
