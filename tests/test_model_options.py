"""The learnability options of the model config: conv stem, pixel standardization, proprio masks, the open
cross-attention gate, the privileged input and the privileged probe (shapes, effects, finite gradients)."""
import dataclasses
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atvla_jax import config, policy
from atvla_jax.conv_stem import stem_channels
from atvla_jax.dit_block import CROSS_GATE
from atvla_jax.vision_encoder import vision_encoder

sys.path.insert(0, os.path.dirname(__file__))
from tiny import TINY  # noqa: E402

B = 3


def _cfg(**kw):
    return config.get("sim_small", variant="Ex0", **{**TINY, "adaln_zero": True, **kw})


def _batch(cfg, seed=0):
    r = np.random.default_rng(seed)
    s = cfg.image_size
    return {"slow": {"images": jnp.asarray(r.random((B, cfg.n_cameras, s, s, 3)), jnp.float32),
                     "instruction": jnp.asarray(r.integers(3, 100, (B, 6)), jnp.int32)},
            "fast": {"state": jnp.asarray(r.normal(size=(B, 14)), jnp.float32),
                     "privileged": jnp.asarray(r.normal(size=(B, 8)), jnp.float32)},
            "actions": jnp.asarray(r.normal(size=(B, cfg.chunk, 14)), jnp.float32),
            "action_mask": jnp.ones((B, cfg.chunk)), "contact": jnp.zeros((B,)),
            "aux_privileged": jnp.asarray(r.normal(size=(B, 8)), jnp.float32)}


def test_conv_stem_keeps_the_token_grid_and_differs_from_linear():
    cfg = _cfg(vision_stem="conv", stem_channels=8)
    assert stem_channels(cfg) == [8, 8, 16, 32]  # patch 8: one stride-1 conv and three stride-2 convs
    params = policy.init(jax.random.PRNGKey(0), cfg)
    assert "stem" in params["slow"]["vision"] and "patch_embed" not in params["slow"]["vision"]
    tokens = vision_encoder(params["slow"]["vision"], _batch(cfg)["slow"]["images"], cfg)
    assert tokens.shape == (B, cfg.n_image_tokens, cfg.slow_width) and bool(jnp.all(jnp.isfinite(tokens)))
    with pytest.raises(ValueError, match="power-of-2"):
        _cfg(vision_stem="conv", patch_size=3, image_size=12)
    with pytest.raises(ValueError, match="vision_stem"):
        _cfg(vision_stem="resnet")


def test_standard_image_norm_changes_the_tokens_only_through_the_pixels():
    a, b = _cfg(), _cfg(image_norm="standard")
    params = policy.init(jax.random.PRNGKey(0), a)  # same leaves for both
    images = _batch(a)["slow"]["images"]
    ta = vision_encoder(params["slow"]["vision"], images, a)
    tb = vision_encoder(params["slow"]["vision"], images, b)
    assert not np.allclose(ta, tb)
    with pytest.raises(ValueError, match="image_norm"):
        _cfg(image_norm="imagenet")


@pytest.mark.parametrize("proprio,moving", [("full", True), ("grip", False), ("none", False)])
def test_proprio_hides_the_pose_dims(proprio, moving):
    cfg = _cfg(proprio=proprio)
    params = policy.init(jax.random.PRNGKey(0), cfg)
    from atvla_jax.state_encoder import state_encoder
    s = jnp.zeros((1, 14))
    pose_moved = state_encoder(params["state_encoder"], s.at[0, 0].set(3.0), cfg)
    grip_moved = state_encoder(params["state_encoder"], s.at[0, 13].set(3.0), cfg)
    base = state_encoder(params["state_encoder"], s, cfg)
    assert bool(jnp.any(pose_moved != base)) == moving
    assert bool(jnp.any(grip_moved != base)) == (proprio != "none")


def test_cross_gate_open_starts_the_gate_at_one_and_lets_images_move_the_actions():
    closed, opened = _cfg(), _cfg(cross_gate_open=True)
    p0, p1 = policy.init(jax.random.PRNGKey(0), closed), policy.init(jax.random.PRNGKey(0), opened)
    for blk in p1["expert"]["blocks"]:
        np.testing.assert_array_equal(blk["modulation"][CROSS_GATE], 1.0)
    obs = {**_batch(closed)["slow"], **_batch(closed)["fast"]}
    other = {**obs, "images": obs["images"][::-1]}
    key = jax.random.PRNGKey(1)
    for params, cfg, moves in ((p0, closed, False), (p1, opened, True)):
        a, _ = policy.policy_apply(params, obs, key, cfg)
        b, _ = policy.policy_apply(params, other, key, cfg)
        assert bool(jnp.any(jnp.abs(a - b) > 1e-6)) == moves  # adaLN-Zero: the slow stream is cut off at init


def test_privileged_input_and_probe_loss_have_finite_gradients():
    cfg = _cfg(privileged_dim=8, aux_privileged=1.0, adaln_zero=False)
    params = policy.init(jax.random.PRNGKey(0), cfg)
    batch = _batch(cfg)
    (total, metrics), grads = jax.jit(jax.value_and_grad(lambda p, b: policy.loss(p, b, jax.random.PRNGKey(2), cfg),
                                                         has_aux=True))(params, batch)  # one compile, not per op
    assert np.isclose(float(total), float(metrics["action_loss"] + metrics["probe_loss"]), rtol=1e-5)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads))
    assert float(jnp.abs(grads["privileged_probe"]["mlp"]["fc2"]["w"]).sum()) > 0
    assert float(jnp.abs(grads["slow"]["vision"]["patch_embed"]["w"]).sum()) > 0
    # the privileged input moves the state token; a missing one is a clear error
    obs = {**batch["slow"], **batch["fast"]}
    a, _ = policy.policy_apply(params, obs, jax.random.PRNGKey(3), cfg)
    b, _ = policy.policy_apply(params, {**obs, "privileged": obs["privileged"] + 1.0}, jax.random.PRNGKey(3), cfg)
    assert not np.allclose(a, b)
    from atvla_jax.observations import ObservationError
    with pytest.raises(ObservationError, match="privileged"):
        policy.policy_apply(params, {k: v for k, v in obs.items() if k != "privileged"}, jax.random.PRNGKey(3), cfg)
    without = dataclasses.replace(cfg, aux_privileged=0.0)
    with pytest.raises(ObservationError, match="aux_privileged"):
        policy.loss(params, {k: v for k, v in batch.items() if k != "aux_privileged"}, jax.random.PRNGKey(2), cfg)
    assert "privileged_probe" not in policy.init(jax.random.PRNGKey(0), without)


def test_image_swap_of_chosen_cameras_only():
    """train.image_sensitivity's per-camera swap: no camera swapped moves nothing, all cameras is the default swap,
    one camera changes a third of the images' pixels."""
    from train.image_sensitivity import image_sensitivity
    from train.normalization import NormStats
    cfg = _cfg(cross_gate_open=True)
    params = policy.init(jax.random.PRNGKey(0), cfg)
    b = _batch(cfg)
    batch = {"slow": b["slow"], "fast": {"state": b["fast"]["state"]}, "actions": b["actions"]}
    stats = NormStats(*(np.zeros(14, np.float32) if i % 2 == 0 else np.ones(14, np.float32) for i in range(4)))
    key = jax.random.PRNGKey(1)
    none = image_sensitivity(params, batch, key, cfg, stats, cameras=())
    assert none["image_mm"] == 0.0 and none["cache_change"] == 0.0 and none["image_change"] == 0.0
    every = image_sensitivity(params, batch, key, cfg, stats, cameras=tuple(range(cfg.n_cameras)))
    assert every == image_sensitivity(params, batch, key, cfg, stats)
    one = image_sensitivity(params, batch, key, cfg, stats, cameras=(1,))
    assert 0.0 < one["image_change"] < every["image_change"] and one["image_mm"] > 0.0


def test_probe_error_by_distance_bins_each_frame_once_by_the_right_grippers_distance():
    from train.image_sensitivity import probe_error_by_distance
    from train.normalization import NormStats
    cfg = _cfg(aux_privileged=1.0)
    params = policy.init(jax.random.PRNGKey(0), cfg)
    b = _batch(cfg)
    truth = np.zeros((B, 8), np.float32)                    # the object at the origin, unit stats: raw = normalized
    state = np.zeros((B, 14), np.float32)
    state[:, 7] = [0.01, 0.05, 0.5]                          # right gripper 1 cm, 5 cm, 50 cm from it
    state[2, 13] = 1.0                                        # the far one's gripper closed
    batch = {"slow": b["slow"], "fast": {"state": jnp.asarray(state)}, "aux_privileged": jnp.asarray(truth)}
    ones, zeros = np.ones(14, np.float32), np.zeros(14, np.float32)
    stats = NormStats(zeros, ones, zeros, ones, privileged_mean=np.zeros(8, np.float32),
                      privileged_std=np.ones(8, np.float32))
    rows = probe_error_by_distance(params, batch, cfg, stats, edges=(0.0, 0.03, 0.1, 1.0))
    assert [r["frames"] for r in rows] == [1, 1, 1] and [r["open_frames"] for r in rows] == [1, 1, 0]
    from atvla_jax.privileged_probe import privileged_probe
    from atvla_jax.slow_stream import slow_tokens
    tokens, mask = slow_tokens(params["slow"], batch["slow"], cfg)
    read = np.asarray(privileged_probe(params["privileged_probe"], tokens, mask))
    np.testing.assert_allclose([r["object_mm"] for r in rows], 1000 * np.linalg.norm(read[:, :3], axis=-1), rtol=1e-5)
    assert rows[2]["open_object_mm"] is None
