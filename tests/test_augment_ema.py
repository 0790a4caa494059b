"""The copycat remedies of train/: random image shift, state noise / dropout (train/augment.py), the weight
EMA (train/ema.py), and a tiny stage that keeps an EMA, saves it, resumes it and evaluates with it."""
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from train import augment, checkpoint, ema, policy, sharding
from train.config import TrainConfig
from train.dataset import DemoDataset
from train.synthetic import write_synthetic_shards
from train.trainer import load_policy, train_stage

sys.path.insert(0, os.path.dirname(__file__))
from tiny import TINY  # noqa: E402


def _images(seed=0, shape=(4, 3, 8, 8, 3)):
    return jnp.asarray(np.random.default_rng(seed).random(shape), jnp.float32)


# ---------------------------------------------------------------- random shift
def test_random_shift_is_a_crop_of_the_edge_padded_image():
    images, pad = _images(), 2
    out = augment.random_shift(jax.random.key(0), images, pad)
    assert out.shape == images.shape and out.dtype == images.dtype
    padded = np.pad(np.asarray(images), ((0, 0), (0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    h, w = images.shape[2:4]
    shifts = set()
    for b in range(images.shape[0]):
        for c in range(images.shape[1]):
            found = [(dy, dx) for dy in range(2 * pad + 1) for dx in range(2 * pad + 1)
                     if np.array_equal(out[b, c], padded[b, c, dy:dy + h, dx:dx + w])]
            assert found, (b, c)
            shifts.add(found[0])
    assert len(shifts) > 1  # independent per sample and camera


def test_random_shift_zero_is_identity_and_keys_differ():
    images = _images(1)
    assert augment.random_shift(jax.random.key(0), images, 0) is images
    a = augment.random_shift(jax.random.key(0), images, 3)
    b = augment.random_shift(jax.random.key(1), images, 3)
    assert not np.array_equal(a, b)
    np.testing.assert_array_equal(a, augment.random_shift(jax.random.key(0), images, 3))


def test_state_noise_and_dropout():
    state = jnp.ones((2000, 14), jnp.float32)
    key = jax.random.key(0)
    assert augment.state_noise(key, state, 0.0) is state and augment.state_dropout(key, state, 0.0) is state
    noisy = augment.state_noise(key, state, 0.1)
    assert abs(float(jnp.std(noisy - state)) - 0.1) < 0.005
    dropped = augment.state_dropout(key, state, 0.3)
    zero_rows = np.all(np.asarray(dropped) == 0, axis=1)
    assert np.all((np.asarray(dropped) == 1) | zero_rows[:, None])  # a whole state or nothing
    assert abs(zero_rows.mean() - 0.3) < 0.04


def test_make_augment_off_is_none_and_on_touches_only_images_and_state():
    assert augment.make_augment() is None and TrainConfig().augment() is None
    batch = {"slow": {"images": _images(2), "instruction": jnp.zeros((4, 5), jnp.int32)},
             "fast": {"state": jnp.ones((4, 14)), "tactile": {"force6d": jnp.ones((4, 4, 6))}},
             "actions": jnp.ones((4, 4, 14))}
    out = jax.jit(augment.make_augment(shift=2, noise=0.1, dropout=0.5))(jax.random.key(0), batch)
    assert jax.tree.structure(out) == jax.tree.structure(batch)
    assert not np.array_equal(out["slow"]["images"], batch["slow"]["images"])
    assert not np.array_equal(out["fast"]["state"], batch["fast"]["state"])
    for same in (lambda b: b["slow"]["instruction"], lambda b: b["fast"]["tactile"]["force6d"], lambda b: b["actions"]):
        np.testing.assert_array_equal(same(out), same(batch))
    with pytest.raises(ValueError, match="state_dropout"):
        TrainConfig(state_dropout=1.0)


# ---------------------------------------------------------------- EMA
def test_ema_decay_zero_copies_params_and_two_steps_match_by_hand():
    tree = lambda a, b: {"w": jnp.full((2, 2), a, jnp.float32), "b": jnp.full((2,), b, jnp.float32)}
    start, p1, p2 = tree(0.0, 1.0), tree(1.0, 3.0), tree(2.0, -1.0)
    copied = ema.update(ema.init(start), p1, 0, 0.0)
    jax.tree.map(np.testing.assert_array_equal, copied, p1)
    # decay 0.5 with the warm-up min(d, (1+s)/(10+s)): d = 0.1 after step 0, 2/11 after step 1
    e = ema.update(ema.update(ema.init(start), p1, 0, 0.5), p2, 1, 0.5)
    d0, d1 = 0.1, 2.0 / 11.0
    for k, x0, x1, x2 in (("w", 0.0, 1.0, 2.0), ("b", 1.0, 3.0, -1.0)):
        want = d1 * (d0 * x0 + (1 - d0) * x1) + (1 - d1) * x2
        np.testing.assert_allclose(e[k], want, rtol=1e-6)
    assert float(ema.decay_at(10**6, 0.999)) == pytest.approx(0.999)  # the warm-up ends at the decay
    frozen = ema.update(ema.init(start), p1, 0, 0.5, trainable={"w": True, "b": False})
    np.testing.assert_array_equal(frozen["b"], start["b"])  # frozen leaves keep their (unchanged) value


# ---------------------------------------------------------------- a tiny stage with EMA + augmentation
@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    return write_synthetic_shards(str(tmp_path_factory.mktemp("demos")), episodes=3, horizon=12, image_size=16)


def _flat(tree):
    return {k: np.asarray(v) for k, v in checkpoint.flatten(tree).items()}


def test_stage_with_ema_saves_resumes_and_loads_the_average(demos, tmp_path):
    cfg = policy.make_config("sim_small", "Ex0", **TINY)
    ds = DemoDataset(demos, tactile_format=None)
    mesh = sharding.make_mesh(1)
    tcfg = TrainConfig(steps=3, batch_size=4, lr=1e-2, warmup_steps=1, log_every=1, ema_decay=0.9,
                       aug_shift=2, state_noise=0.1, state_dropout=0.3)
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    state, _ = train_stage(a, cfg, tcfg, ds, mesh, progress=False)
    last = checkpoint.latest(os.path.join(a, "ckpt"))
    arrays, meta = checkpoint.load_flat(last)
    assert {k[len("ema/"):] for k in arrays if k.startswith("ema/")} == {k for k in _flat(state.params)}
    lp = load_policy(a)
    assert lp.weights == "ema"
    for k, v in _flat(lp.params).items():
        np.testing.assert_array_equal(v, arrays["ema/" + k], err_msg=k)
    raw = load_policy(a, weights="params")
    assert raw.weights == "params"
    assert any(not np.array_equal(v, _flat(raw.params)[k]) for k, v in _flat(lp.params).items())

    # stopped at step 2 and resumed: the same params and EMA as the uninterrupted run
    train_stage(b, cfg, tcfg, ds, mesh, until=2, progress=False)
    train_stage(b, cfg, tcfg, ds, mesh, progress=False)
    arrays_b, _ = checkpoint.load_flat(checkpoint.latest(os.path.join(b, "ckpt")))
    for k in arrays:
        if k.startswith(("params/", "ema/")):
            np.testing.assert_allclose(arrays_b[k], arrays[k], rtol=1e-6, atol=1e-7, err_msg=k)

    # fine-tuning from it starts from the average: with the slow stream frozen, its slow params (and their
    # EMA) after a step are the init checkpoint's EMA, bit for bit
    d = str(tmp_path / "d")
    ft = TrainConfig(steps=1, batch_size=4, log_every=1, ema_decay=0.9, freeze_slow=True)
    state_d, _ = train_stage(d, cfg, ft, ds, mesh, init_from=lp, progress=False)
    assert json.load(open(os.path.join(d, "config.json")))["init_weights"] == "ema"
    _, meta_d = checkpoint.load_flat(checkpoint.latest(os.path.join(d, "ckpt")))  # the init's provenance is kept
    assert meta_d["extra"]["init_from"] == {"step": meta["step"], "sha256": meta["sha256"], "weights": "ema"}
    for tree in (state_d.params, state_d.ema):
        for k, v in _flat(tree["slow"]).items():
            np.testing.assert_array_equal(v, arrays["ema/slow/" + k], err_msg=k)

    # a run without EMA has no ema leaves, returns its raw params, and refuses weights="ema"
    c = str(tmp_path / "c")
    train_stage(c, cfg, TrainConfig(steps=1, batch_size=4, log_every=1), ds, mesh, progress=False)
    assert load_policy(c).weights == "params"
    with pytest.raises(checkpoint.CheckpointError, match="no weight EMA"):
        load_policy(c, weights="ema")


def test_checkpoint_from_before_the_options_resumes(demos, tmp_path):
    """A checkpoint whose train config lacks the new fields resumes as if they were off."""
    cfg = policy.make_config("sim_small", "Ex0", **TINY)
    ds = DemoDataset(demos, tactile_format=None)
    mesh = sharding.make_mesh(1)
    tcfg = TrainConfig(steps=2, batch_size=4, log_every=1)
    run = str(tmp_path / "old")
    train_stage(run, cfg, tcfg, ds, mesh, until=1, progress=False)
    meta_file = os.path.join(checkpoint.latest(os.path.join(run, "ckpt")), "meta.json")
    meta = json.load(open(meta_file))
    for k in ("ema_decay", "aug_shift", "state_noise", "state_dropout"):
        del meta["extra"]["train_config"][k]
    del meta["meta_sha256"]  # as a checkpoint from before then: no meta hash either (an edit of a hashed one is refused)
    json.dump(meta, open(meta_file, "w"))
    state, _ = train_stage(run, cfg, tcfg, ds, mesh, progress=False)
    assert int(state.step) == 2 and state.ema is None
    with pytest.raises(checkpoint.CheckpointError, match="ema_decay"):
        train_stage(run, cfg, TrainConfig(steps=2, batch_size=4, ema_decay=0.9), ds, mesh, progress=False)
