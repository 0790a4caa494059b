"""Training promises: L = L_a + 0.01 L_g, finite gradients everywhere, a tiny batch can be overfit."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atvla_jax import config, policy
from atvla_jax.flow_matching import flow_matching_loss
from atvla_jax.tactile_gate import gate_loss
from test_model import make_obs

# adaLN-Zero gates are 0 at init, which blocks the gradient to the slow stream: use a random expert
TINY = config.get("sim_small", slow_layers=1, expert_layers=2, chunk=8, adaln_zero=False)
# one compiled loss-and-gradient program per config, shared by the tests below
loss_and_grad = jax.jit(jax.value_and_grad(policy.loss, has_aux=True), static_argnames="cfg")


def make_batch(seed, cfg, batch=4):
    obs = make_obs(seed, cfg, batch)
    rng = np.random.default_rng(seed + 100)
    mask = np.ones((batch, cfg.chunk), np.float32)
    mask[0, cfg.chunk // 2:] = 0  # an episode that ends inside the chunk
    return {"slow": obs, "fast": make_obs(seed + 1, cfg, batch), "actions": rng.standard_normal(
        (batch, cfg.chunk, 14)).astype(np.float32), "action_mask": mask,
            "contact": (np.arange(batch) % 2).astype(np.float32)}


@pytest.mark.parametrize("variant", ["Ex3", "Ex7"])  # force6d (same path as marker2d) and vt_image
def test_all_gradients_are_finite_and_reach_every_used_part(variant):
    cfg = dataclasses.replace(TINY, variant=variant)
    params = policy.init(jax.random.key(0), cfg)
    (total, metrics), grads = loss_and_grad(params, make_batch(1, cfg), jax.random.key(1), cfg=cfg)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads))
    for part in params:
        assert sum(float(jnp.abs(g).sum()) for g in jax.tree.leaves(grads[part])) > 0, part
    if cfg.uses_gate:
        np.testing.assert_allclose(total, metrics["action_loss"] + 0.01 * metrics["gate_loss"], rtol=1e-6)
    else:
        np.testing.assert_allclose(total, metrics["action_loss"], rtol=1e-6)


def test_gate_loss_is_binary_cross_entropy():
    logit = jnp.array([-2.0, 0.0, 3.0])
    label = jnp.array([0.0, 1.0, 1.0])
    p = jax.nn.sigmoid(logit)
    expected = -jnp.mean(label * jnp.log(p) + (1 - label) * jnp.log(1 - p))
    np.testing.assert_allclose(gate_loss(logit, label), expected, rtol=1e-5)


def test_masked_chunk_steps_do_not_count_in_the_action_loss():
    # (padded steps still enter the expert as noisy input tokens, so train pads them with real-looking actions)
    rng = np.random.default_rng(0)
    v, u = (jnp.asarray(rng.standard_normal((3, 8, 14)), jnp.float32) for _ in range(2))
    mask = jnp.asarray(np.arange(8)[None, :] < np.array([[8], [3], [5]]), jnp.float32)
    loss = flow_matching_loss(v, u, mask)
    np.testing.assert_allclose(loss, jnp.square(v - u).mean(-1)[mask > 0].mean(), rtol=1e-6)
    v_far = v + 100.0 * (1.0 - mask)[..., None]
    np.testing.assert_allclose(flow_matching_loss(v_far, u, mask), loss, rtol=1e-6)


def test_a_tiny_batch_is_overfit():
    """Fixed batch, fixed noise and flow times: the loss must fall >= 10x within a few hundred steps."""
    cfg = dataclasses.replace(TINY, variant="Ex3")
    params = policy.init(jax.random.key(5), cfg)
    batch, key = make_batch(6, cfg), jax.random.key(7)
    lr, b1, b2, eps = 3e-3, 0.9, 0.999, 1e-8  # a few lines of Adam, only for this test (train/ owns AdamW)

    @jax.jit
    def adam(params, g, m, v, i):
        m = jax.tree.map(lambda m, g: b1 * m + (1 - b1) * g, m, g)
        v = jax.tree.map(lambda v, g: b2 * v + (1 - b2) * g * g, v, g)
        c1, c2 = 1 - b1 ** (i + 1), 1 - b2 ** (i + 1)
        params = jax.tree.map(lambda p, m, v: p - lr * (m / c1) / (jnp.sqrt(v / c2) + eps), params, m, v)
        return params, m, v

    m = jax.tree.map(jnp.zeros_like, params)
    v = jax.tree.map(jnp.zeros_like, params)
    batch = jax.device_put(batch)
    losses = []
    for i in range(300):
        (total, _), g = loss_and_grad(params, batch, key, cfg=cfg)
        params, m, v = adam(params, g, m, v, i)
        losses.append(total)
    losses = np.asarray(jax.device_get(losses))
    assert np.all(np.isfinite(losses))
    assert losses[-10:].mean() * 10 <= losses[:3].mean(), (losses[:3], losses[-10:])


def test_flow_times_follow_beta_1p5_1():
    t = np.asarray(policy.sample_time(jax.random.key(0), 20000, TINY))
    assert t.min() >= 0.001 and t.max() <= 1.0
    # Beta(1.5, 1): mean 0.6, P(t < 0.5) = 0.5 ** 1.5
    assert abs(t.mean() - (0.6 * 0.999 + 0.001)) < 0.01
    assert abs((t < 0.5).mean() - 0.5**1.5) < 0.015
