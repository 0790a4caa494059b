"""ACT's temporal ensembling (train/temporal_ensemble.py): the executed action is the exp(-k * i)-weighted mean,
oldest first, of every chunk's prediction for the current step."""
import jax.numpy as jnp
import numpy as np
import pytest

from train import temporal_ensemble


def test_the_executed_action_is_acts_weighted_mean_over_the_chunks_so_far():
    H, A, k, steps = 4, 2, 0.3, 7
    chunks = np.random.default_rng(0).normal(size=(steps, H, A)).astype(np.float32)
    ens = temporal_ensemble.init(H, A)
    for t in range(steps):
        action, ens = temporal_ensemble.step(ens, jnp.asarray(chunks[t]), k)
        # predictions for step t: chunk s at offset t - s, for the last H chunks, oldest first
        preds = np.stack([chunks[s, t - s] for s in range(max(0, t - H + 1), t + 1)])
        w = np.exp(-k * np.arange(len(preds)))
        np.testing.assert_allclose(np.asarray(action), (w[:, None] * preds).sum(0) / w.sum(), rtol=1e-5, atol=1e-6)


def test_k_zero_is_the_plain_mean_and_one_chunk_is_its_first_action():
    ens = temporal_ensemble.init(3, 1)
    a, ens = temporal_ensemble.step(ens, jnp.array([[1.0], [2.0], [3.0]]), 0.0)
    assert float(a[0]) == 1.0
    a, ens = temporal_ensemble.step(ens, jnp.array([[5.0], [6.0], [7.0]]), 0.0)
    assert float(a[0]) == pytest.approx((2.0 + 5.0) / 2)


def test_eval_config_asks_for_exec_steps_one():
    from train.evaluate import EvalConfig
    with pytest.raises(ValueError, match="exec_steps must be 1"):
        EvalConfig(exec_steps=4, temporal_ensemble=0.01)
    with pytest.raises(ValueError, match="temporal_ensemble"):
        EvalConfig(exec_steps=1, temporal_ensemble=-1.0)
    assert EvalConfig(exec_steps=1, temporal_ensemble=0.01).temporal_ensemble == 0.01
