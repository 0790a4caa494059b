"""Unit tests of train/: AdamW against a hand-computed step, schedule, clipping, Wilson intervals,
checkpoints (round trip, corrupt, mismatched), dataset offset sampling and masks."""
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from train import checkpoint
from train.dataset import DemoDataset, chunk_indices, sample_offsets
from train.optimizer import AdamWConfig, adamw, clip_by_global_norm, warmup_cosine
from train.synthetic import write_synthetic_shards
from train.wilson import wilson_interval


# ---------------------------------------------------------------- optimizer
def test_adamw_matches_hand_computed_two_steps():
    cfg = AdamWConfig(lr=0.1, warmup_steps=0, total_steps=10**9, min_lr_ratio=1.0, b1=0.9, b2=0.99,
                      eps=1e-8, weight_decay=0.5, clip_norm=0.0)
    opt = adamw(cfg)
    w = np.array([[1.0, -2.0], [0.5, 3.0]], np.float32)  # ndim 2: decayed
    b = np.array([0.3, -0.7], np.float32)                  # ndim 1: not decayed
    params = {"w": jnp.asarray(w), "b": jnp.asarray(b)}
    g1 = {"w": np.array([[0.2, -0.1], [0.4, 0.0]], np.float32), "b": np.array([1.0, -3.0], np.float32)}
    g2 = {"w": np.array([[-0.3, 0.5], [0.1, 0.2]], np.float32), "b": np.array([0.5, 0.5], np.float32)}
    state = opt.init(params)
    p = params
    for step, g in enumerate((g1, g2)):
        p, state, stats = opt.update(step, jax.tree.map(jnp.asarray, g), state, p)

    # by hand, numpy float64
    def hand(x, grads, decay):
        m = v = 0.0
        for t, g in enumerate(grads, start=1):
            m = 0.9 * m + 0.1 * g
            v = 0.99 * v + 0.01 * g * g
            upd = (m / (1 - 0.9 ** t)) / (np.sqrt(v / (1 - 0.99 ** t)) + 1e-8)
            x = x - 0.1 * (upd + (0.5 * x if decay else 0.0))
        return x

    np.testing.assert_allclose(p["w"], hand(w.astype(np.float64), [g1["w"], g2["w"]], True), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(p["b"], hand(b.astype(np.float64), [g1["b"], g2["b"]], False), rtol=1e-5, atol=1e-6)


def test_frozen_leaves_are_untouched_and_cost_no_moments():
    opt = adamw(AdamWConfig(lr=0.1, warmup_steps=0), trainable={"a": True, "b": False})
    params = {"a": jnp.ones((3, 3)), "b": jnp.ones((3, 3))}
    state = opt.init(params)
    assert state.mu["b"].shape == () and state.mu["a"].shape == (3, 3)
    grads = {"a": jnp.ones((3, 3)), "b": jnp.ones((3, 3))}
    new, _, _ = opt.update(0, grads, state, params)
    np.testing.assert_array_equal(new["b"], params["b"])
    assert float(jnp.abs(new["a"] - params["a"]).max()) > 0


def test_warmup_then_cosine():
    cfg = AdamWConfig(lr=1.0, warmup_steps=10, total_steps=110, min_lr_ratio=0.1)
    lr = lambda s: float(warmup_cosine(s, cfg))
    assert lr(0) == pytest.approx(0.1) and lr(9) == pytest.approx(1.0)
    assert lr(10) == pytest.approx(1.0)
    assert lr(60) == pytest.approx(0.1 + 0.45 * (1 + math.cos(math.pi * 0.5)))
    assert lr(110) == pytest.approx(0.1) and lr(500) == pytest.approx(0.1)
    assert all(lr(s) >= lr(s + 1) for s in range(10, 120))


def test_global_norm_clipping():
    grads = {"x": jnp.array([3.0, 0.0]), "y": jnp.array([[4.0]])}  # global norm 5
    clipped, norm = clip_by_global_norm(grads, 1.0)
    assert float(norm) == pytest.approx(5.0)
    np.testing.assert_allclose(clipped["x"], [0.6, 0.0], rtol=1e-6)
    np.testing.assert_allclose(clipped["y"], [[0.8]], rtol=1e-6)
    same, _ = clip_by_global_norm(grads, 10.0)
    np.testing.assert_allclose(same["x"], grads["x"])


# ---------------------------------------------------------------- Wilson
@pytest.mark.parametrize("x,n,low,high", [
    (0, 10, 0.0, 0.2775), (5, 10, 0.2366, 0.7634), (10, 10, 0.7225, 1.0),
    (81, 263, 0.2553, 0.3662),  # Wilson (1927) style textbook example
])
def test_wilson_known_values(x, n, low, high):
    lo, hi = wilson_interval(x, n)
    assert lo == pytest.approx(low, abs=1e-4) and hi == pytest.approx(high, abs=1e-4)


def test_wilson_rejects_impossible_counts():
    with pytest.raises(ValueError):
        wilson_interval(11, 10)


# ---------------------------------------------------------------- checkpoints
def _tree(seed=0):
    r = np.random.default_rng(seed)
    return {"params": {"enc": {"w": r.normal(size=(3, 4)).astype(np.float32)}, "blocks": [
        {"b": r.normal(size=(4,)).astype(np.float32)}, {"b": r.normal(size=(4,)).astype(np.float32)}]},
        "step": np.int32(7)}


def test_checkpoint_round_trip_and_latest(tmp_path):
    tree = _tree()
    checkpoint.save(str(tmp_path), 5, tree, extra={"config": {"a": 1}})
    path = checkpoint.save(str(tmp_path), 12, _tree(1), extra={"config": {"a": 1}})
    assert checkpoint.latest(str(tmp_path)) == path
    restored, meta = checkpoint.restore(os.path.join(tmp_path, "step_0000005"), _tree(3))
    jax.tree.map(np.testing.assert_array_equal, restored, tree)
    assert meta["step"] == 5 and meta["extra"]["config"] == {"a": 1}
    assert "params/blocks/1/b" in meta["leaves"]


def test_corrupt_checkpoint_gives_clear_error(tmp_path):
    path = checkpoint.save(str(tmp_path), 1, _tree())
    file = os.path.join(path, "arrays.npz")
    data = bytearray(open(file, "rb").read())
    data[len(data) // 2] ^= 0xFF
    open(file, "wb").write(bytes(data))
    with pytest.raises(checkpoint.CheckpointError, match="corrupt"):
        checkpoint.restore(path, _tree())
    os.remove(os.path.join(path, "meta.json"))
    with pytest.raises(checkpoint.CheckpointError, match="meta.json"):
        checkpoint.restore(path, _tree())


def test_mismatched_checkpoint_names_the_difference(tmp_path):
    path = checkpoint.save(str(tmp_path), 1, _tree(), extra={"model_config": {"width": 8}})
    other = _tree()
    other["params"]["enc"]["w"] = np.zeros((3, 5), np.float32)
    other["params"]["new"] = np.zeros((2,), np.float32)
    with pytest.raises(checkpoint.CheckpointError) as e:
        checkpoint.restore(path, other)
    assert "params/enc/w" in str(e.value) and "params/new" in str(e.value)
    _, meta = checkpoint.load_flat(path)
    with pytest.raises(checkpoint.CheckpointError, match="width"):
        checkpoint.check_extra(meta, "model_config", {"width": 16}, path)


# ---------------------------------------------------------------- dataset
def test_offsets_respect_k_lt_h_lt_H():
    rng = np.random.default_rng(0)
    H = 8
    h, k = sample_offsets(rng, 20000, H, dual_stream=True)
    assert h.min() == 2 and h.max() == H - 1  # 1 < h < H, every value reached
    assert (k >= 0).all() and (k < h).all() and k.max() == H - 2
    # k is uniform given h: for h = 4 each of 0..3 shows up about a quarter of the time
    frac = np.bincount(k[h == 4], minlength=4) / (h == 4).sum()
    np.testing.assert_allclose(frac, 0.25, atol=0.03)
    h0, k0 = sample_offsets(rng, 100, H, dual_stream=False)
    assert (h0 == 1).all() and (k0 == 0).all()


def test_chunk_mask_past_episode_end():
    idx, mask = chunk_indices(np.array([3, 0]), np.array([5, 10]), 4)
    np.testing.assert_array_equal(idx, [[3, 4, 4, 4], [0, 1, 2, 3]])
    np.testing.assert_array_equal(mask, [[1, 1, 0, 0], [1, 1, 1, 1]])


def test_dataset_batches_follow_the_offset_contract(tmp_path):
    root = write_synthetic_shards(str(tmp_path / "demos"), episodes=3, horizon=12, lengths=[12, 7, 5])
    ds = DemoDataset(root, tactile_format="force6d")
    rng = np.random.default_rng(1)
    b = ds.sample(rng, 256, chunk=6, dual_stream=True)
    assert b["slow"]["images"].shape == (256, 3, 32, 32, 3) and b["slow"]["images"].dtype == np.uint8
    assert b["fast"]["tactile"]["force6d"].shape == (256, 4, 6)
    assert b["actions"].shape == (256, 6, 14) and b["action_mask"].shape == (256, 6)
    assert (b["offset"] < b["ratio"]).all() and (b["ratio"] < 6).all() and b["offset"].max() > 0
    # every sample: fast frame t + k inside the episode, slow image from frame t, chunk from t + k on
    d, s, L = ds.data, ds.stats, ds.length
    for i in range(256):
        e, f, k = b["episode"][i], b["frame"][i], b["offset"][i]
        assert 0 <= f - k and f < L[e]
        np.testing.assert_array_equal(b["slow"]["images"][i], d["images"][e, f - k])
        np.testing.assert_allclose(b["fast"]["state"][i] * s.state_std + s.state_mean, d["state"][e, f], atol=1e-5)
        j = np.arange(6)
        np.testing.assert_array_equal(b["action_mask"][i], (f + j < L[e]).astype(np.float32))
        want = d["action"][e, np.minimum(f + j, L[e] - 1)]  # past the end: the last action repeated
        np.testing.assert_allclose(b["actions"][i] * s.action_std + s.action_mean, want, atol=1e-5)
        assert b["contact"][i] == d["contact"][e, f]
    assert (b["action_mask"].sum(1) < 6).any()  # lengths 7 and 5 with H = 6: some chunks are cut
    b0 = ds.sample(np.random.default_rng(1), 64, chunk=6, dual_stream=False)
    assert (b0["offset"] == 0).all()
    # stats come from the valid frames only (episode 2 has 5 of 12)
    valid = np.concatenate([d["action"][e, :L[e]] for e in range(ds.num_episodes)])
    np.testing.assert_allclose(s.action_mean, valid.mean(0), rtol=1e-4, atol=1e-6)


def test_open_loop_action_errors_are_in_world_units():
    import numpy as np
    from train.open_loop import action_errors
    demo = np.zeros((2, 14))
    pred = demo.copy()
    pred[:, 7:10] = [0.003, 0.004, 0.0]  # right arm 5 mm off
    pred[:, 13] = 0.5
    err = action_errors(pred, demo)
    assert abs(err["right_pos_mm"] - 5.0) < 1e-9 and err["left_pos_mm"] == 0.0 and err["right_grip"] == 0.5
    assert action_errors(pred, demo, mask=np.zeros(2, bool)) == {}


def test_relative_actions_decode_to_the_demo_targets(tmp_path):
    """Relative chunks (pose dims minus the fast frame's state, grip absolute) decode back to the demo's
    absolute targets; the stats say which action space they belong to and survive the checkpoint JSON."""
    from train.action_space import GRIP_DIMS, decode, to_absolute, to_relative
    from train.normalization import NormStats, denormalize
    root = write_synthetic_shards(str(tmp_path / "demos"), episodes=3, horizon=12, lengths=[12, 7, 5])
    ds = DemoDataset(root, tactile_format=None, relative_chunk=6)
    s = ds.stats
    assert s.relative_actions and not DemoDataset(root, tactile_format=None).stats.relative_actions
    b = ds.sample(np.random.default_rng(2), 64, chunk=6, dual_stream=True)
    d, L = ds.data, ds.length
    state = denormalize(b["fast"]["state"], s.state_mean, s.state_std)
    absolute = decode(b["actions"], state, s)
    for i in range(64):
        e, f = b["episode"][i], b["frame"][i]
        np.testing.assert_allclose(absolute[i], d["action"][e, np.minimum(f + np.arange(6), L[e] - 1)], atol=1e-5)
    rel = to_relative(d["action"][0, None, :6], d["state"][0, 0])
    np.testing.assert_array_equal(rel[..., GRIP_DIMS], d["action"][0, None, :6][..., GRIP_DIMS])
    assert np.abs(rel[..., :6] - (d["action"][0, :6, :6] - d["state"][0, 0, :6])).max() < 1e-6
    np.testing.assert_allclose(to_absolute(rel, d["state"][0, 0]), d["action"][0, None, :6], atol=1e-6)
    back = NormStats.from_json(s.to_json())
    assert back.relative_actions is True and np.array_equal(back.action_std, s.action_std)
    old = {k: v for k, v in s.to_json().items() if k != "relative_actions"}  # checkpoints from before the flag
    assert NormStats.from_json(old).relative_actions is False


def test_per_chunk_step_action_stats_standardize_each_step_and_decode_to_the_demo_targets(tmp_path):
    """`per_step_stats`: one action mean/std per chunk step and dimension `[H, 14]`; each step of the training
    chunks is then zero-mean unit-std on its own (pose dims), the chunks decode back to the demo's absolute targets
    (whole chunks and first-step prefixes), the stats survive the checkpoint JSON, and absolute actions refuse it."""
    from train.action_space import decode
    from train.normalization import STEP_STD_FLOOR, NormStats, action_stats, compute_stats, denormalize
    root = write_synthetic_shards(str(tmp_path / "demos"), episodes=4, horizon=16, lengths=[16, 11, 9, 16])
    ds = DemoDataset(root, tactile_format=None, relative_chunk=6, per_step_stats=True)
    s = ds.stats
    assert s.per_step and s.action_mean.shape == (6, 14) and s.action_std.shape == (6, 14)
    assert not DemoDataset(root, tactile_format=None, relative_chunk=6).stats.per_step
    chunks = ds._relative_chunks(6)  # [frames, 6, 14]
    z = (chunks - s.action_mean) / s.action_std
    moving = chunks.std(0) > STEP_STD_FLOOR  # dims with a spread (the floor keeps fixed ones from blowing up)
    np.testing.assert_allclose(z.mean(0), 0.0, atol=1e-4)
    np.testing.assert_allclose(z.std(0)[moving], 1.0, atol=1e-4)
    b = ds.sample(np.random.default_rng(3), 48, chunk=6, dual_stream=True)
    d, L = ds.data, ds.length
    state = denormalize(b["fast"]["state"], s.state_mean, s.state_std)
    absolute = decode(b["actions"], state, s)
    first = decode(b["actions"][:, :1], state, s)  # a prefix decodes with the first step's stats
    for i in range(48):
        e, f = b["episode"][i], b["frame"][i]
        np.testing.assert_allclose(absolute[i], d["action"][e, np.minimum(f + np.arange(6), L[e] - 1)], atol=1e-5)
    np.testing.assert_allclose(first[:, 0], absolute[:, 0], atol=1e-6)
    back = NormStats.from_json(s.to_json())
    assert back.per_step and np.array_equal(back.action_std, s.action_std)
    with pytest.raises(ValueError, match="a chunk of 7 steps"):
        action_stats(s, 7)
    with pytest.raises(ValueError, match="need relative chunks"):
        compute_stats(d["state"][0], d["action"][0], relative_actions=False, per_step=True)
