"""The replay rung and the evaluation seeds: the demos' actions replayed open loop from the demos' keys
reproduce the demos; eval episodes are new scenes for a new seed and the demos' scenes with --on-demos."""
import os

import numpy as np
import pytest

import envs_mjx
from envs_mjx.generate import generate
from envs_mjx.rollout import episode_keys as demo_keys
import envs_mjx.tasks as tasks_lib
from train import main as cli
from train import replay
from train.evaluate import episode_keys

# 60 steps: with seed 3 both episodes grasp (frames 41 and 30) but do not place, so flags change mid-episode.
TASK, EPISODES, SEED, HORIZON, IMAGE = "pick_place", 2, 3, 60, 8


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("demos"))
    generate([TASK], EPISODES, SEED, out, chunk=EPISODES, image_size=IMAGE, horizon=HORIZON, progress=False)
    return out


def test_replay_reproduces_the_recorded_demos(demos):
    r = replay.replay_task(demos, TASK)
    assert r["episodes"] == EPISODES and r["horizon"] == HORIZON and r["seed"] == SEED
    assert r["nonfinite_episodes"] == [] and r["max_state_abs_diff"] <= 1e-5, r["state_max_abs_diff"]
    assert r["flag_mismatch_frames"] == [0] * EPISODES
    _, demo, _ = replay.load_demos(demos, TASK)
    flags = demo["success"]
    assert flags[:, 0].sum() == 0 and flags[:, -1].any(), "the test should see a stage being reached"
    for s, p, f in zip(r["scripted"], r["replay"], r["replay_final"]):
        assert s["successes"] == p["successes"] <= f["successes"]  # sticky: the last action only adds
    assert r["ratio"][0] == 1.0 and r["ratio"][1] is None  # grasped in both, placed in none


def test_replay_from_another_scene_does_not_reproduce(demos):
    """The check has teeth: episode 1's actions from episode 0's scene (and vice versa) diverge."""
    manifest, demo, chunk = replay.load_demos(demos, TASK)
    env = replay.replay_env(TASK, manifest["image_size"], manifest["horizon"])
    keys = demo_keys(SEED, EPISODES, salt=tasks_lib.task_id(TASK))
    _, frames = replay.run_replay(env, keys[::-1], demo["action"], chunk)
    assert np.abs(frames["state"] - demo["state"]).max() > 1e-3 or np.any(frames["success"] != demo["success"])


def test_eval_keys_follow_the_seed_and_the_demo_seed():
    n, batch, tid = 5, 4, tasks_lib.task_id(TASK)

    def keys(seed, demo_seed=None):
        calls = episode_keys(seed, tid, n, batch, demo_seed)
        assert [k.shape[0] for k, _ in calls] == [batch, batch]
        return (np.concatenate([np.asarray(k) for k, _ in calls])[:n],
                np.concatenate([np.asarray(r) for _, r in calls])[:n])

    policy_a, reset_a = keys(1000)
    policy_b, reset_b = keys(1001)
    np.testing.assert_array_equal(reset_a, keys(1000)[1])
    assert not np.any(np.all(reset_a == reset_b, axis=-1)), "a new eval seed must give new scenes"
    assert not np.any(np.all(policy_a == policy_b, axis=-1))
    policy_d, reset_d = keys(1000, demo_seed=SEED)
    np.testing.assert_array_equal(reset_d, np.asarray(demo_keys(SEED, n, salt=tid)))
    np.testing.assert_array_equal(policy_d, policy_a)  # only the scenes move to the demos'


def test_eval_seed_flags_reach_the_eval_config(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    os.makedirs("some/ckpt")  # eval checks that its --models exist before any work
    base = ["eval", "--run", str(tmp_path / "run"), "--models", "some/ckpt", "--eval-tasks", TASK, "--episodes", "3"]
    ecfg = cli.eval_config(cli.parse_args(base + ["--seed", "2"]))
    assert ecfg.seed == 1002 and ecfg.demo_seed is None and ecfg.episodes == 3
    ecfg = cli.eval_config(cli.parse_args(base + ["--eval-seed", "7", "--on-demos", "5"]))
    assert ecfg.seed == 7 and ecfg.demo_seed == 5
    seen = {}

    def fake_evaluate_models(paths, tasks, ecfg, out, **kw):
        seen.update(paths=paths, tasks=tasks, ecfg=ecfg)
        return []

    import train.closed_loop
    monkeypatch.setattr(train.closed_loop, "evaluate_models", fake_evaluate_models)
    assert cli.main(base + ["--eval-seed", "11", "--compile-cache", "", "--no-progress"]) == 0
    assert seen["paths"] == ["some/ckpt"] and seen["tasks"] == [TASK]
    assert seen["ecfg"].seed == 11 and seen["ecfg"].demo_seed is None


def test_the_demo_manifest_records_the_physics_revision_and_merge_keeps_it(demos, tmp_path):
    import json

    from train.demos import merge
    manifest = json.load(open(os.path.join(demos, "manifest.json")))
    assert manifest["physics"] == {TASK: tasks_lib.get(TASK).physics} and tasks_lib.get(TASK).physics >= 1
    merged = json.load(open(os.path.join(merge([demos], str(tmp_path / "merged")), "manifest.json")))
    assert merged["physics"] == manifest["physics"]
