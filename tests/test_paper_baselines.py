"""The tactile baselines of Table 1 (atvla_jax.baselines): shapes, touch reaching the actions, finite gradients, a loss
that decreases on a tiny batch, and the RDP PCA; through `train.policy`, the path training and evaluation take."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atvla_jax import config
from atvla_jax.baselines import rdp
from train import policy
from train.optimizer import AdamWConfig, adamw

TINY = config.get("sim_small", slow_layers=1, expert_layers=1, chunk=4, slow_width=32, slow_heads=2, slow_kv_heads=2,
                  slow_head_dim=16, expert_width=32, expert_heads=2, expert_kv_heads=1, expert_head_dim=16,
                  tactile_hidden=32, time_embed_dim=16, adaln_zero=False, max_text_tokens=8)
BATCH = 3


def make_batch(cfg, seed=0, batch=BATCH):
    rng = np.random.default_rng(seed)
    s, v = cfg.image_size, cfg.vt_image_size
    instruction = rng.integers(1, cfg.vocab_size, (batch, cfg.max_text_tokens)).astype(np.int32)
    instruction[:, -2:] = 0
    return {
        "slow": {"images": rng.random((batch, cfg.n_cameras, s, s, 3), np.float32), "instruction": instruction},
        "fast": {"state": rng.standard_normal((batch, cfg.state_dim)).astype(np.float32),
                 "tactile": {"marker2d": rng.standard_normal((batch, 4, 63, 2)).astype(np.float32),
                             "vt_image": rng.random((batch, 4, v, v, 3), np.float32)}},
        "actions": rng.standard_normal((batch, cfg.chunk, cfg.action_dim)).astype(np.float32),
        "action_mask": np.ones((batch, cfg.chunk), np.float32),
        "contact": np.ones((batch,), np.float32),
    }


@pytest.fixture(scope="module", params=["VTLA", "RDP"])
def baseline(request):
    cfg = dataclasses.replace(TINY, variant=request.param)
    return cfg, policy.init_params(jax.random.key(0), cfg)


def sample(params, slow, fast, key, cfg):
    """Both streams under one jit, as the closed-loop rollout traces them."""
    return jax.jit(lambda p, s, f, k: policy.fast_stream(p, policy.slow_stream(p, s, cfg), f, k, cfg))(
        params, slow, fast, key)


def test_the_baselines_are_variants_that_read_their_papers_touch():
    vtla, rdp_cfg = (dataclasses.replace(TINY, variant=v) for v in ("VTLA", "RDP"))
    assert (vtla.is_baseline, vtla.tactile_format, vtla.uses_gate, vtla.dual_stream) == (True, "vt_image", False, False)
    assert (rdp_cfg.is_baseline, rdp_cfg.tactile_format, rdp_cfg.uses_gate, rdp_cfg.dual_stream) == (
        True, "marker2d", False, True)
    assert not TINY.is_baseline and policy.model_of(TINY) is policy.model
    assert policy.config_from_json(policy.config_to_json(vtla)) == vtla  # a checkpoint's config reads back


def test_streams_give_finite_chunks_and_touch_changes_them(baseline):
    cfg, params = baseline
    b = make_batch(cfg, 1)
    actions, touch = sample(params, b["slow"], b["fast"], jax.random.key(1), cfg)
    assert actions.shape == (BATCH, cfg.chunk, cfg.action_dim) and touch.shape == (BATCH,)
    assert np.isfinite(np.asarray(actions)).all()
    np.testing.assert_array_equal(touch, 1.0)
    no_touch = {**b["fast"], "tactile": jax.tree.map(np.zeros_like, b["fast"]["tactile"])}
    other, _ = sample(params, b["slow"], no_touch, jax.random.key(1), cfg)
    assert np.max(np.abs(np.asarray(actions - other))) > 1e-4  # touch reaches the actions
    shape = jax.eval_shape(lambda: policy.init_params(jax.random.key(0), cfg))  # what load_policy restores into
    assert jax.tree.structure(shape) == jax.tree.structure(params)


def test_gradients_are_finite_and_reach_the_touch_encoder(baseline):
    cfg, params = baseline
    grads, metrics = jax.jit(jax.grad(lambda p, b, k: policy.loss(p, b, k, cfg), has_aux=True))(
        params, make_batch(cfg, 2), jax.random.key(3))
    assert np.isfinite(float(metrics["loss"]))
    assert all(np.isfinite(np.asarray(g)).all() for g in jax.tree.leaves(grads))
    touch = "tactile_vit" if cfg.variant == "VTLA" else "tactile_encoder"
    assert sum(float(jnp.sum(jnp.abs(g))) for g in jax.tree.leaves(grads[touch])) > 0
    assert sum(float(jnp.sum(jnp.abs(g))) for g in jax.tree.leaves(grads["slow"])) > 0
    if cfg.variant == "RDP":  # the fitted PCA is a constant: no gradient, and never trained
        assert all(float(jnp.max(jnp.abs(g))) == 0 for g in jax.tree.leaves(grads["fixed"]))
        mask = policy.trainable_mask(params, freeze_slow=False)
        assert not any(jax.tree.leaves(mask["fixed"])) and all(jax.tree.leaves(mask["expert"]))


def test_loss_decreases_on_a_tiny_batch(baseline):
    cfg, params = baseline
    batch, key = make_batch(cfg, 4), jax.random.key(5)
    opt = adamw(AdamWConfig(lr=3e-3, warmup_steps=0, total_steps=40, weight_decay=0.0),
                policy.trainable_mask(params, freeze_slow=False))

    @jax.jit
    def step(i, params, state):
        (value, _), grads = jax.value_and_grad(lambda p: policy.loss(p, batch, key, cfg), has_aux=True)(params)
        params, state, _ = opt.update(i, grads, state, params)
        return params, state, value

    state, losses = opt.init(params), []
    for i in range(40):
        params, state, value = step(i, params, state)
        losses.append(float(value))
    assert losses[-1] < 0.5 * losses[0], losses[::8]


def test_vtla_loads_a_pretrained_vlm_stand_in():
    cfg = dataclasses.replace(TINY, variant="VTLA")
    vanilla = policy.init_params(jax.random.key(9), dataclasses.replace(TINY, variant="Ex0"))
    _, report = policy.init_from_pretrained(jax.random.key(0), cfg, {"slow": vanilla["slow"]})
    assert report["copied"] and all(name.startswith("slow/") for name in report["copied"])
    assert not [n for n in report["fresh"] if n.startswith("slow/")]  # every VLM leaf fits


def test_rdp_pca_recovers_a_low_dimensional_marker_field():
    rng = np.random.default_rng(0)
    basis = np.linalg.qr(rng.standard_normal((504, 3)))[0]  # the markers move in a 3-D subspace
    coeffs = rng.standard_normal((400, 3)) * np.array([5.0, 2.0, 0.5])
    frames = (coeffs @ basis.T + 0.3).reshape(400, 4, 63, 2)
    pca = rdp.fit_pca(frames, dims=4)
    top = pca["components"][:, :3]
    np.testing.assert_allclose(np.linalg.svd(top.T @ basis, compute_uv=False), 1.0, atol=1e-6)  # spans the subspace
    reduced = np.asarray(rdp.reduce_touch(jax.tree.map(jnp.asarray, pca), jnp.asarray(frames, jnp.float32)))
    np.testing.assert_allclose(reduced[:, :3].std(0, ddof=1), 1.0, rtol=1e-3)  # whitened
    np.testing.assert_allclose(reduced.mean(0), 0.0, atol=1e-3)
    params = policy.init_params(jax.random.key(0), dataclasses.replace(TINY, variant="RDP"))
    fitted = rdp.with_pca(params, rdp.fit_pca(frames))  # 16 components, the last 13 of zero variance
    assert jax.tree.map(jnp.shape, fitted) == jax.tree.map(jnp.shape, params)
    assert np.isfinite(np.asarray(fitted["fixed"]["pca"]["scale"])).all()
