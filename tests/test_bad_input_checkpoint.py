"""Checkpoints hash what they load, meta.json included, and refuse what cannot be right (issue 14): an edited
meta.json, NaN weights, a negative step, missing fields (named), stats that are not finite or not positive.
A checkpoint from before the meta hash (the shipped one) still loads."""
import json
import os
import sys

import jax
import numpy as np
import pytest

from atvla_jax import config
from train import checkpoint
from train import policy as train_policy
from train.main import SHIPPED
from train.normalization import NormStats
from train.trainer import load_policy

sys.path.insert(0, os.path.dirname(__file__))
from tiny import TINY  # noqa: E402

CFG = config.get("sim_small", variant="Ex0", **TINY)


def write_policy(root, params=None) -> str:
    """A params-only policy checkpoint of CFG under `root` (as train.export writes one); returns its step folder."""
    params = params if params is not None else jax.device_get(train_policy.model.init(jax.random.PRNGKey(0), CFG))
    ones, zeros = np.ones(14, np.float32), np.zeros(14, np.float32)
    extra = {"model_config": train_policy.config_to_json(CFG), "norm_stats": NormStats(zeros, ones, zeros, ones).to_json(),
             "tokenizer": {}, "tasks": ["stamp"]}
    return checkpoint.save(os.path.join(root, "ckpt"), 1, {"params": params}, extra)


def edit_meta(path, edit, keep_hash=False):
    file = os.path.join(path, "meta.json")
    meta = json.load(open(file))
    edit(meta)
    if not keep_hash:
        meta.pop("meta_sha256", None)  # as a checkpoint from before the meta hash
    json.dump(meta, open(file, "w"))


def test_an_edited_meta_json_is_refused_but_reformatting_is_not(tmp_path):
    path = write_policy(str(tmp_path))
    meta = json.load(open(os.path.join(path, "meta.json")))
    json.dump(meta, open(os.path.join(path, "meta.json"), "w"), indent=4)  # same content, other layout
    assert load_policy(str(tmp_path)).cfg == CFG
    edit_meta(path, lambda m: m["extra"]["model_config"].update(gate_threshold=0.3), keep_hash=True)
    with pytest.raises(checkpoint.CheckpointError, match="meta.json was edited or is corrupt"):
        load_policy(str(tmp_path))


def test_a_checkpoint_without_a_meta_hash_still_loads_and_its_fields_are_checked(tmp_path):
    path = write_policy(str(tmp_path))
    edit_meta(path, lambda m: None)  # an old checkpoint: no meta_sha256
    assert load_policy(str(tmp_path)).cfg == CFG
    edit_meta(path, lambda m: m["extra"]["norm_stats"].update(action_std=[0.0] * 14))
    with pytest.raises(checkpoint.CheckpointError, match=r"\['action_std'\] = \[0.0, .*expected finite values > 0"):
        load_policy(str(tmp_path))
    edit_meta(path, lambda m: m["extra"]["norm_stats"].update(action_std=[1.0] * 14, state_mean=[0.0] * 3))
    with pytest.raises(checkpoint.CheckpointError, match=r"\['state_mean'\] has shape \[3\], expected \[14\]"):
        load_policy(str(tmp_path))
    h = CFG.chunk  # per-chunk-step action stats load; a wrong chunk length does not
    edit_meta(path, lambda m: m["extra"]["norm_stats"].update(state_mean=[0.0] * 14, action_mean=[[0.0] * 14] * h,
                                                              action_std=[[1.0] * 14] * h))
    assert load_policy(str(tmp_path)).stats.per_step
    edit_meta(path, lambda m: m["extra"]["norm_stats"].update(action_std=[[1.0] * 14] * (h + 1)))
    wrong = rf"\['action_std'\] has shape \[{h + 1}, 14\], expected \[14\] or, per chunk step, \[{h}, 14\]"
    with pytest.raises(checkpoint.CheckpointError, match=wrong):
        load_policy(str(tmp_path))
    edit_meta(path, lambda m: m["extra"]["norm_stats"].update(action_mean=[0.0] * 14, action_std=[1.0] * 14))
    edit_meta(path, lambda m: m["extra"]["norm_stats"].update(state_mean=[float("nan")] * 14))
    with pytest.raises(checkpoint.CheckpointError, match=r"\['state_mean'\] = \[nan"):
        load_policy(str(tmp_path))
    edit_meta(path, lambda m: m["extra"]["norm_stats"].update(state_mean=[0.0] * 14))
    edit_meta(path, lambda m: m["extra"]["model_config"].update(gate_threshold=5.0))
    with pytest.raises(ValueError, match=r"model_config: gate_threshold=5.0: expected a probability"):
        load_policy(str(tmp_path))


@pytest.mark.parametrize("drop, message", [
    (lambda m: m.pop("sha256"), r"meta.json has no 'sha256'"),
    (lambda m: m.pop("leaves"), r"meta.json has no 'leaves'"),
    (lambda m: m.update(step="7"), r"meta.json 'step' = '7': expected an integer >= 0"),
    (lambda m: m["extra"].pop("model_config"), r"meta.json has no extra\['model_config'\]"),
    (lambda m: m["extra"].pop("norm_stats"), r"meta.json has no extra\['norm_stats'\]"),
    (lambda m: m["extra"]["norm_stats"].pop("state_std"), r"extra\['norm_stats'\] has no 'state_std'"),
    (lambda m: m["extra"].update(model_config=[1, 2]), r"extra\['model_config'\] must be a JSON object"),
])
def test_a_meta_json_missing_a_field_names_it(tmp_path, drop, message):
    path = write_policy(str(tmp_path))
    edit_meta(path, drop)
    with pytest.raises(checkpoint.CheckpointError, match=message):
        load_policy(str(tmp_path))


def test_nan_weights_are_neither_saved_nor_loaded(tmp_path):
    params = jax.tree.map(np.array, train_policy.model.init(jax.random.PRNGKey(0), CFG))
    params["expert"]["action_in"]["w"][0, 0] = np.nan
    with pytest.raises(ValueError, match=r"refusing to save step 1: non-finite values in 1 leaves "
                                         r"\(params/expert/action_in/w\)"):
        write_policy(str(tmp_path / "a"), params)
    assert checkpoint.latest(str(tmp_path / "a" / "ckpt")) is None  # nothing written
    path = write_policy(str(tmp_path / "b"))  # a clean one, then NaN written into it behind the saver's back
    file = os.path.join(path, "arrays.npz")
    with np.load(file) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["params/expert/action_in/w"][0, 0] = np.nan
    np.savez(file, **arrays)
    edit_meta(path, lambda m: m.update(sha256=checkpoint._sha256(file)))  # consistent hash: only the values are bad
    with pytest.raises(checkpoint.CheckpointError, match=r"non-finite values in 1 leaves \(params/expert/action_in/w\)"):
        load_policy(str(tmp_path / "b"))


def test_a_negative_step_is_refused(tmp_path):
    for step in (-1, 1.5, True):
        with pytest.raises(ValueError, match=rf"step={step!r}: expected an integer >= 0"):
            checkpoint.save(str(tmp_path), step, {"w": np.zeros(2, np.float32)})
    assert os.listdir(tmp_path) == []  # used to write step_-000001, which latest() never finds


def test_a_checkpoint_written_before_the_meta_hash_still_loads(tmp_path):
    import shutil
    src = checkpoint.latest(os.path.join(SHIPPED, "ckpt"))
    path = str(tmp_path / "ckpt" / os.path.basename(src))
    shutil.copytree(src, path)
    meta_file = os.path.join(path, "meta.json")
    assert "meta_sha256" in json.load(open(meta_file))  # the shipped one has it
    meta = json.load(open(meta_file))
    del meta["meta_sha256"]
    json.dump(meta, open(meta_file, "w"))
    meta = checkpoint.read_meta(path)  # every check but the meta hash
    assert meta["extra"]["model_config"]["variant"] == "Ex0"
