"""Fig. 3's measure (train/attention_mass.py): attention mass on token sets of a hand-built map, the target tokens of
a hand-placed camera, the phases, and the whole measure on a tiny model."""
import dataclasses

import jax
import numpy as np
import pytest

from atvla_jax import config
from envs_mjx import camera as camera_lib
from train import attention_mass as am
from train import policy
from train.normalization import NormStats
from train.trainer import LoadedPolicy

CAMERAS = ("head", "left_wrist", "right_wrist")


def test_shares_of_a_hand_built_attention_map():
    # 3 cameras of 2 x 2 patches (12 image tokens) + 4 text tokens, the last one padding
    n_tokens, target = 16, np.zeros((2, 3, 2, 2), bool)
    target[0, 1, 0, 1] = True  # frame 0: the target is patch (0, 1) of camera 1 = token 4 + 1 = 5
    target[1, 2, 1, :] = True  # frame 1: the bottom row of camera 2 = tokens 10, 11
    mask = np.ones((2, n_tokens), bool)
    mask[:, 15] = False
    w0 = np.zeros((2, n_tokens))
    w0[0, [5, 0, 14]] = [0.5, 0.3, 0.2]
    w0[1, [10, 11, 3, 12]] = [0.1, 0.1, 0.6, 0.2]
    # layers and heads disagree, their mean is w0; the other query (the action tokens) is noise
    weights = np.random.default_rng(0).random((2, 2, 2, 3, n_tokens))  # [L, F, Hq, S, T]
    for layer in range(2):
        for head in range(2):
            delta = np.zeros((2, n_tokens))
            delta[0, [5, 0]] = np.array([0.1, -0.1]) * (1 if layer == head else -1)
            weights[layer, :, head, 0] = w0 + delta
    shares = am.attention_shares(weights, am.token_sets(target, n_tokens, CAMERAS), mask)
    np.testing.assert_allclose(shares["target"]["share"], [0.5, 0.2])
    np.testing.assert_allclose(shares["head"]["share"], [0.3, 0.6])
    np.testing.assert_allclose(shares["left_wrist"]["share"], [0.5, 0.0])
    np.testing.assert_allclose(shares["right_wrist"]["share"], [0.0, 0.2])
    np.testing.assert_allclose(shares["text"]["share"], [0.2, 0.2])
    np.testing.assert_allclose(shares["target"]["chance"], [1 / 15, 2 / 15])  # the pad token is not valid
    np.testing.assert_allclose(shares["text"]["chance"], [3 / 15, 3 / 15])


def test_projection_inverts_the_renderers_pixel_rays():
    pos = np.array([0.3, -0.5, 0.8])
    xmat = camera_lib.look_at(pos, [0.0, 0.1, 0.0])
    dirs = camera_lib.pixel_dirs(55.0, 32, 32)
    for i, j in [(3, 20), (16, 16), (31, 0)]:
        point = pos + 2.0 * xmat @ dirs[i * 32 + j]
        uv, depth = am.project_points(point[None], pos[None], xmat[None], np.array([55.0]), 32)
        np.testing.assert_allclose(uv[0, 0], [i + 0.5, j + 0.5], atol=1e-4)
        assert depth[0, 0] > 0


def test_target_tokens_of_a_hand_placed_camera():
    # camera at the origin looking down -z, 90 deg: pixel = ((1 - y/-z), (x/-z + 1)) * 16 at 32 px; 4 x 4 patches of 8 px
    pos, xmat, fovy = np.zeros((1, 3)), np.eye(3)[None], np.array([90.0])
    point = np.array([[0.26, 0.25, -1.0]])  # row 12, col 20.16: patch (1, 2)
    tiny = am.target_token_mask(point, pos, xmat, fovy, 32, 8, radius=0.01)[0]
    assert set(zip(*np.nonzero(tiny))) == {(1, 2)}
    # r = 0.3 m -> 4.8 px: the four neighbours are within reach, the diagonal patches (>= 5.5 px away) are not
    wide = am.target_token_mask(point, pos, xmat, fovy, 32, 8, radius=0.3)[0]
    assert set(zip(*np.nonzero(wide))) == {(1, 2), (0, 2), (2, 2), (1, 1), (1, 3)}
    behind = am.target_token_mask(np.array([[0.0, 0.0, 1.0]]), pos, xmat, fovy, 32, 8)[0]
    assert not behind.any()
    two = am.target_points(np.arange(8.0), two_arms=True)
    np.testing.assert_array_equal(two, [[0, 1, 2], [3, 4, 5]])


def test_phases_and_episode_clustered_intervals():
    contact = np.array([0, 0, 1, 1, 0, 0, 0, 1, 0])
    episode = np.array([0, 0, 0, 0, 0, 1, 1, 1, 1])
    step = np.array([0, 4, 8, 12, 16, 0, 4, 8, 12])
    ph = am.phases(contact, episode, step)
    np.testing.assert_array_equal(np.flatnonzero(ph["before"]), [0, 1, 5, 6])  # frame 4 (released) is neither
    np.testing.assert_array_equal(np.flatnonzero(ph["during"]), [2, 3, 7])
    mean, ci = am.cluster_mean_ci(np.full(6, 0.25), np.array([0, 0, 1, 1, 2, 2]))
    assert mean == 0.25 and ci == pytest.approx([0.25, 0.25])
    _, ci = am.cluster_mean_ci(np.array([0.0, 0.0, 1.0, 1.0]), np.array([0, 0, 1, 1]))
    assert ci == pytest.approx([0.0, 1.0])  # two episodes: the interval spans them, not four frames


def test_measure_on_a_tiny_gated_model():
    cfg = config.get("sim_small", variant="Ex3", slow_layers=1, expert_layers=1, chunk=4, slow_width=32,
                     slow_heads=2, slow_kv_heads=2, slow_head_dim=16, expert_width=32, expert_heads=2,
                     expert_kv_heads=1, expert_head_dim=16, tactile_hidden=32, gate_hidden=16, time_embed_dim=16,
                     adaln_zero=False, max_text_tokens=8)
    stats = NormStats(*(np.zeros(14, np.float32) if i % 2 == 0 else np.ones(14, np.float32) for i in range(4)))
    lp = LoadedPolicy(params=policy.init_params(jax.random.key(0), cfg), cfg=cfg, stats=stats, meta={})
    rng = np.random.default_rng(0)
    f = 6
    pos = np.array([0.0, -0.6, 0.9])
    frames = {
        "images": rng.integers(0, 255, (f, 3, 32, 32, 3), np.uint8),
        "instruction": np.tile(np.arange(1, 9, dtype=np.int32), (f, 1)),
        "state": rng.standard_normal((f, 14)).astype(np.float32),
        "tactile_force6d": rng.standard_normal((f, 4, 6)).astype(np.float32),
        "privileged": np.tile(np.array([0.0, 0.0, 0.02, 1, 0, 0, 0, 0], np.float32), (f, 1)),
        "contact": np.array([0, 0, 1, 0, 1, 1], np.float32), "episode": np.array([0, 0, 0, 1, 1, 1]),
        "step": np.array([0, 4, 8, 0, 4, 8]),
        "cam_pos": np.tile(pos, (f, 3, 1)), "cam_xmat": np.tile(camera_lib.look_at(pos, [0, 0, 0]), (f, 3, 1, 1)),
        "fovy": np.full(3, 60.0),
    }
    out = am.measure(lp, frames, two_arms=False, camera_names=CAMERAS, key=jax.random.key(1))
    assert set(out["queries"]) == {"state", "tactile", "gate"}
    for query in out["queries"].values():
        during = query["during"]
        assert during["target"]["frames"] == 3 and 0 < during["target"]["mean"] < 1
        total = sum(during[name]["mean"] for name in (*CAMERAS, "text"))
        assert total == pytest.approx(1.0, abs=1e-5)  # the sets partition the valid tokens
        assert 0 < during["target"]["chance"] < during["head"]["chance"]
    assert out["queries"]["state"]["during"]["target"]["mean"] != out["queries"]["tactile"]["during"]["target"]["mean"]
    heat = np.asarray(out["examples"]["during"]["heat"]["tactile"])
    assert heat.shape == (3, 4, 4) and np.asarray(out["examples"]["before"]["target"]).any()
    with pytest.raises(ValueError, match="gated"):
        policy.model.cross_attention_maps(lp.params, {}, jax.random.key(0), dataclasses.replace(cfg, variant="Ex0"),
                                          query="tactile")
