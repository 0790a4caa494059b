"""Non-finite data never reaches training silently (issue 14): a demo episode with a NaN or inf frame is
dropped and named, stats must be finite, a NaN loss stops training at once with the step and the batch's
episodes, and a time budget stops a stage cleanly with a checkpoint that resumes."""
import json
import os
import sys

import numpy as np
import pytest

from train import checkpoint, policy, sharding
from train.config import TrainConfig
from train.dataset import DemoDataset
from train.loop import NonFiniteLoss
from train.normalization import compute_stats
from train.synthetic import write_synthetic_shards
from train.trainer import train_stage

sys.path.insert(0, os.path.dirname(__file__))
from tiny import TINY  # noqa: E402


def _poison(root, field, episode, frame, value=np.nan):
    """Write `value` into one frame of one episode of the manifest's first shard."""
    with open(os.path.join(root, "manifest.json")) as f:
        path = os.path.join(root, json.load(f)["shards"][0]["file"])
    with np.load(path) as z:
        arrays = {k: z[k].copy() for k in z.files}
    arrays[field][episode, frame].flat[0] = value
    np.savez(path, **arrays)
    return episode


def test_dataset_drops_and_names_episodes_with_nonfinite_frames(tmp_path, capsys):
    root = write_synthetic_shards(str(tmp_path / "d"), episodes=4, horizon=10, image_size=16)
    clean = DemoDataset(root, tactile_format="force6d")
    assert clean.dropped == []
    _poison(root, "state", 1, 3)
    _poison(root, "force6d", 2, 0, np.inf)
    ds = DemoDataset(root, tactile_format="force6d")
    assert ds.dropped == [1, 2]
    assert ds.num_episodes == clean.num_episodes - 2
    assert "dropping 2 of" in capsys.readouterr().err
    assert all(np.isfinite(v).all() for v in ds.data.values() if np.issubdtype(v.dtype, np.floating))
    # a field the dataset does not read does not drop the episode
    assert DemoDataset(root, tactile_format=None).dropped == [1]


def test_nonfinite_stats_are_refused():
    x = np.zeros((5, 14), np.float32)
    bad = x.copy()
    bad[2, 3] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        compute_stats(bad, x)
    with pytest.raises(ValueError, match=r"\['action'\]"):
        compute_stats(x, bad)


def test_nan_loss_stops_training_with_the_step_and_episodes(tmp_path, monkeypatch):
    root = write_synthetic_shards(str(tmp_path / "d"), episodes=3, horizon=10, image_size=16)
    ds = DemoDataset(root, tactile_format=None)
    cfg = policy.make_config("sim_small", "Ex0", **TINY)
    real_sample = ds.sample

    def sample(rng, batch_size, *a, **k):  # training batches from step 2 on carry a NaN state (past the guard)
        b = real_sample(rng, batch_size, *a, **k)
        if batch_size == 2:  # not the image-swap probe's batch
            if sample.calls >= 2:
                b["fast"]["state"][0, 0] = np.nan
            sample.calls += 1
        return b
    sample.calls = 0
    monkeypatch.setattr(ds, "sample", sample)
    out = str(tmp_path / "run")
    with pytest.raises(NonFiniteLoss) as e:
        train_stage(out, cfg, TrainConfig(steps=6, batch_size=2, log_every=1), ds, sharding.make_mesh(1),
                    progress=False)
    assert e.value.step == 2
    assert any("drew episodes" in n for n in e.value.__notes__)
    assert checkpoint.latest(os.path.join(out, "ckpt")) is None  # nothing of the NaN state was saved


def test_time_budget_stops_saves_and_resumes(tmp_path):
    root = write_synthetic_shards(str(tmp_path / "d"), episodes=2, horizon=10, image_size=16)
    ds = DemoDataset(root, tactile_format=None)
    cfg = policy.make_config("sim_small", "Ex0", **TINY)
    out = str(tmp_path / "run")
    tcfg = TrainConfig(steps=50, batch_size=2, log_every=1)
    state, _ = train_stage(out, cfg, tcfg, ds, sharding.make_mesh(1), progress=False, max_seconds=1e-9)
    assert int(state.step) == 1  # the budget is checked after each step
    assert os.path.basename(checkpoint.latest(os.path.join(out, "ckpt"))) == "step_0000001"
    state, _ = train_stage(out, cfg, tcfg, ds, sharding.make_mesh(1), progress=False, until=3)
    assert int(state.step) == 3


def test_successful_only_keeps_the_episodes_that_reached_every_sub_stage(tmp_path):
    """`train.dataset.successful_only` (pretrain's --successful-demos) drops the demos whose oracle failed a sub-stage
    and refuses a task left with none."""
    from train.dataset import successful_only
    root = write_synthetic_shards(str(tmp_path / "d"), episodes=4, horizon=10, n_stages=2)
    with open(os.path.join(root, "manifest.json")) as f:
        paths = [os.path.join(root, s["file"]) for s in json.load(f)["shards"]]  # stamp's, pick_place's

    def set_stage(path, edit):
        with np.load(path) as z:
            arrays = {k: z[k].copy() for k in z.files}
        edit(arrays["stage"])
        np.savez(path, **arrays)
        return arrays

    for path in paths:  # every episode reaches both sub-stages in its last frames
        set_stage(path, lambda st: st.__setitem__((slice(None), slice(-3, None)), 2))
    load = lambda: DemoDataset(root, tactile_format=None, extra_fields=("stage",), select=successful_only)  # noqa: E731
    assert (load().num_episodes, load().num_read) == (8, 8)
    stamp = set_stage(paths[0], lambda st: st.__setitem__(1, np.minimum(st[1], 1)))  # episode 1 stops after one
    ds = load()
    assert (ds.num_episodes, ds.num_read) == (7, 8)
    kept_states = ds.data["state"][ds.data["task_id"] == 0]
    assert len(kept_states) == 3 and not any(np.array_equal(s, stamp["state"][1]) for s in kept_states)
    set_stage(paths[0], lambda st: st.__setitem__(slice(None), 0))  # no stamp episode succeeds
    with pytest.raises(ValueError, match="no stamp episode reached all its sub-stages"):
        load()


def test_dart_until_grasp_cuts_dart_episodes_to_their_reach_and_keeps_clean_ones_whole(tmp_path):
    """`train.dataset.dart_until_grasp` (pretrain's --dart-until-grasp) on a mix of a clean and a DART folder of the
    same tasks (`train.demos.merge(mix=True)`): DART episodes end where their first sub-stage is done, clean ones are
    whole, and a folder with no DART shard is refused."""
    from train.dataset import dart_until_grasp
    from train.demos import merge
    roots = [write_synthetic_shards(str(tmp_path / name), episodes=3, horizon=10, n_stages=2)
             for name in ("clean", "dart")]
    for root in roots:
        with open(os.path.join(root, "manifest.json")) as f:
            m = json.load(f)
        m.update(image_size=32, task_ids={t: i for i, t in enumerate(m["tasks"])},  # what generate writes
                 instructions={t: t for t in m["tasks"]})
        for s in m["shards"]:  # the first sub-stage done at frame 4, the second at 8
            path = os.path.join(root, s["file"])
            with np.load(path) as z:
                arrays = {k: z[k].copy() for k in z.files}
            arrays["stage"][:] = 0
            arrays["stage"][:, 4:] = 1
            arrays["stage"][:, 8:] = 2
            np.savez(path, **arrays)
        m["action_noise"] = {"sigma": 0.015, "rho": 0.97, "near": 0.01} if root.endswith("dart") else None
        with open(os.path.join(root, "manifest.json"), "w") as f:
            json.dump(m, f)
    with pytest.raises(ValueError, match="appear in more than one"):
        merge(roots, str(tmp_path / "mix"))
    mixed = merge(roots[::-1], str(tmp_path / "mix"), mix=True)  # the DART folder first: its noise is not the mix's
    load = lambda root: DemoDataset(root, tactile_format=None, extra_fields=("stage", "noisy"),  # noqa: E731
                                    select=dart_until_grasp)
    ds = load(mixed)
    assert ds.num_episodes == ds.num_read == 12 and sorted(ds.tasks) == ["pick_place", "stamp"]
    assert ds.data["noisy"].sum() == 6
    assert set(ds.length[ds.data["noisy"]]) == {4} and set(ds.length[~ds.data["noisy"]]) == {10}
    with pytest.raises(ValueError, match="no DART episode"):
        load(roots[0])
