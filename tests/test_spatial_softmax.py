"""Spatial-softmax keypoints (`cfg.keypoints`): the soft-argmax's exact coordinates, sub-pixel motion, the vision
encoder's tokens with keypoints, gradients, and bad values."""
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atvla_jax import config, policy
from atvla_jax.spatial_softmax import pixel_centres, soft_argmax, spatial_softmax
from atvla_jax.vision_encoder import vision_encoder

sys.path.insert(0, os.path.dirname(__file__))
from tiny import TINY  # noqa: E402


def _cfg(**kw):
    return config.get("sim_small", variant="Ex0", **{**TINY, **kw})


def test_soft_argmax_of_a_peak_is_its_pixel_centre():
    h, w = 6, 8
    heat = np.zeros((1, h, w, 3), np.float32)
    for k, (i, j) in enumerate([(0, 0), (2, 5), (5, 7)]):
        heat[0, i, j, k] = 200.0  # softmax puts all of the mass there
    kp = np.asarray(soft_argmax(jnp.asarray(heat), jnp.ones(3)))
    xs, ys = (np.asarray(a) for a in pixel_centres(h, w))
    np.testing.assert_allclose(kp[0], [[xs[0], ys[0]], [xs[5], ys[2]], [xs[7], ys[5]]], atol=1e-6)
    np.testing.assert_allclose([xs[0], ys[-1]], [-1 + 1 / w, 1 - 1 / h], rtol=1e-6)  # centres, not edges


def test_soft_argmax_moves_by_a_fraction_of_a_pixel():
    """Two equal peaks side by side: the keypoint sits half-way; shifting mass between them moves it continuously."""
    heat = np.zeros((3, 4, 4, 1), np.float32)
    heat[:, 1, 1, 0] = 50.0
    heat[0, 1, 2, 0] = 50.0                       # equal: midpoint
    heat[1, 1, 2, 0] = 50.0 + np.log(3.0)         # 3:1 towards column 2
    kp = np.asarray(soft_argmax(jnp.asarray(heat), jnp.ones(1)))[:, 0]
    xs, ys = (np.asarray(a) for a in pixel_centres(4, 4))
    np.testing.assert_allclose(kp[0], [(xs[1] + xs[2]) / 2, ys[1]], atol=1e-6)
    np.testing.assert_allclose(kp[1], [0.25 * xs[1] + 0.75 * xs[2], ys[1]], atol=1e-5)
    np.testing.assert_allclose(kp[2], [xs[1], ys[1]], atol=1e-6)  # one peak


def test_keypoints_add_to_the_tokens_and_leave_the_other_weights_alone():
    base, cfg = _cfg(image_norm="standard"), _cfg(image_norm="standard", keypoints=5, keypoint_channels=4)
    p0, p = (policy.init(jax.random.PRNGKey(0), c)["slow"]["vision"] for c in (base, cfg))
    assert set(p) - set(p0) == {"keypoints", "keypoint_embed"}
    for name in p0:  # the same init as without keypoints: keypoints=0 checkpoints and tests keep their weights
        for a, b in zip(jax.tree.leaves(p0[name]), jax.tree.leaves(p[name])):
            np.testing.assert_array_equal(a, b)
    images = jnp.asarray(np.random.default_rng(0).random((2, cfg.n_cameras, cfg.image_size, cfg.image_size, 3)),
                         jnp.float32)
    kp = spatial_softmax(p["keypoints"], images[:, 0])
    assert kp.shape == (2, 5, 2) and bool(jnp.all(jnp.abs(kp) <= 1.0))
    t0, t = vision_encoder(p0, images, base), vision_encoder(p, images, cfg)
    assert t.shape == t0.shape == (2, cfg.n_image_tokens, cfg.slow_width)
    delta = np.asarray(t - t0).reshape(2, cfg.n_cameras, cfg.tokens_per_camera, -1)
    np.testing.assert_allclose(delta, np.broadcast_to(delta[:, :, :1], delta.shape), atol=1e-5)  # one per camera
    assert np.abs(delta).max() > 1e-3


def test_keypoint_gradients_are_finite_and_nonzero():
    cfg = _cfg(image_norm="standard", keypoints=4, keypoint_channels=4, cross_gate_open=True)
    p = policy.init(jax.random.PRNGKey(1), cfg)
    images = jnp.asarray(np.random.default_rng(1).random((2, cfg.n_cameras, cfg.image_size, cfg.image_size, 3)),
                         jnp.float32)

    def loss(v):
        return jnp.mean(vision_encoder(v, images, cfg)[..., :3] ** 2)

    g = jax.jit(jax.grad(loss))(p["slow"]["vision"])
    for name in ("keypoints", "keypoint_embed"):
        leaves = jax.tree.leaves(g[name])
        assert all(bool(jnp.all(jnp.isfinite(x))) for x in leaves)
        assert max(float(jnp.abs(x).max()) for x in leaves) > 0


def test_bad_keypoints_value_is_a_clear_error():
    with pytest.raises(ValueError, match="keypoints=-1"):
        _cfg(keypoints=-1)
    with pytest.raises(ValueError, match="keypoint_channels=0"):
        _cfg(keypoints=2, keypoint_channels=0)
