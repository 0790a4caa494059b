"""Paired statistics (train/paired.py) on cases with known answers."""
import math

import numpy as np
import pytest

from train.paired import mcnemar_exact, paired_bootstrap_ci, paired_difference


def test_mcnemar_exact_p_values_by_hand():
    assert mcnemar_exact(0, 5) == pytest.approx(2 / 2**5)  # all five discordant pairs favour B: 2 * (1/2)^5
    assert mcnemar_exact(1, 9) == pytest.approx(2 * (1 + 10) / 2**10)  # 2 * P(X <= 1), X ~ Bin(10, 1/2)
    assert mcnemar_exact(9, 1) == mcnemar_exact(1, 9)
    assert mcnemar_exact(3, 3) == 1.0 and mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(0, 300) < 1e-80  # large counts stay exact, no overflow
    with pytest.raises(ValueError):
        mcnemar_exact(-1, 2)


def test_mcnemar_matches_the_binomial_test():
    stats = pytest.importorskip("scipy.stats")
    for n10, n01 in [(2, 7), (10, 25), (40, 41), (0, 12)]:
        assert mcnemar_exact(n10, n01) == pytest.approx(stats.binomtest(n10, n10 + n01, 0.5).pvalue, rel=1e-9)


def test_bootstrap_of_identical_and_opposite_models_is_a_point():
    a = np.random.default_rng(0).random(50) < 0.4
    assert paired_bootstrap_ci(a, a, resamples=500) == (0.0, 0.0)
    assert paired_bootstrap_ci(np.ones(30, bool), np.zeros(30, bool), resamples=500) == (1.0, 1.0)


def test_bootstrap_interval_matches_the_normal_approximation():
    # 400 episodes: A alone succeeds on 100, B alone on 20, both on 60: difference 0.2, per-episode variance 0.26
    a = np.zeros(400, bool)
    b = np.zeros(400, bool)
    a[:100] = True
    b[100:120] = True
    a[120:180] = b[120:180] = True
    lo, hi = paired_bootstrap_ci(a, b, resamples=20_000)
    half = 1.959964 * math.sqrt(0.26 / 400)
    assert lo == pytest.approx(0.2 - half, abs=0.006) and hi == pytest.approx(0.2 + half, abs=0.006)
    # unpaired, the same rates would give a wider interval: pairing removes the shared 60 successes
    assert hi - lo < 2 * 1.96 * math.sqrt(0.4 * 0.6 / 400 + 0.2 * 0.8 / 400)


def test_paired_difference_record_and_seed_spread():
    rng = np.random.default_rng(1)
    n = 200
    b = rng.random(n) < 0.5
    a = np.stack([b.copy() for _ in range(3)])
    for s, extra in enumerate((0, 20, 40)):  # seed s turns `extra` of B's failures into successes
        a[s, np.flatnonzero(~b)[:extra]] = True
    d = paired_difference(a, b, resamples=2000)
    assert d["episodes"] == n and (d["seeds_a"], d["seeds_b"]) == (3, 1)
    assert d["diff_per_seed"] == pytest.approx([0.0, 0.1, 0.2])
    assert d["diff_seed_std"] == pytest.approx(0.1)
    assert d["diff"] == pytest.approx(0.1) and d["a_only"] == 60 and d["b_only"] == 0
    assert d["p_mcnemar"] == pytest.approx(2 / 2**60)
    assert d["ci95"][0] <= 0.1 <= d["ci95"][1]
    assert d["ci95"][0] <= 0.02  # the interval spans the seeds' spread, not only the episodes'
    lo, hi = d["ci95_b"]
    assert lo < d["rate_b"] < hi


def test_unpaired_shapes_are_refused():
    with pytest.raises(ValueError, match="same episodes"):
        paired_difference(np.ones(10, bool), np.ones(11, bool))
    with pytest.raises(ValueError, match="seeds"):
        paired_difference(np.ones((2, 10), bool), np.ones((3, 10), bool))


def test_eval_summaries_keep_per_episode_outcomes_that_pair(tmp_path):
    import json

    from train.evaluate import summarize
    from train.paired import eval_outcomes, main

    # 4 episodes, 2 stages; stage j counts only if every earlier stage was reached too
    a = summarize(np.array([[1, 1], [1, 0], [0, 1], [1, 1]]), ["grasp", "place"], {})
    b = summarize(np.array([[1, 0], [1, 0], [1, 1], [0, 0]]), ["grasp", "place"], {})
    assert a["stages_reached"] == [2, 1, 0, 2] and b["stages_reached"] == [1, 1, 2, 0]
    paths = []
    for name, summ in (("a", a), ("b", b)):
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps({"evals": [{"tasks": {"stamp": {"none": summ}}}]}))
        paths.append(str(path))
    out = eval_outcomes(paths[0])
    np.testing.assert_array_equal(out[("stamp", "none", "place")], [True, False, False, True])
    assert main([*paths, "--json", str(tmp_path / "d.json")]) == 0
    rows = {r["stage"]: r for r in json.loads((tmp_path / "d.json").read_text())["rows"]}
    assert rows["grasp"]["a_only"] == 1 and rows["grasp"]["b_only"] == 1 and rows["grasp"]["diff"] == 0
    assert rows["place"]["a_only"] == 2 and rows["place"]["b_only"] == 1 and rows["place"]["diff"] == 0.25
    old = json.loads(open(paths[0]).read())
    del old["evals"][0]["tasks"]["stamp"]["none"]["stages_reached"]
    (tmp_path / "old.json").write_text(json.dumps(old))
    with pytest.raises(ValueError, match="per-episode"):
        eval_outcomes(str(tmp_path / "old.json"))


def test_gpu_eval_all_json_pairs_as_its_tasks_evals(tmp_path):
    """scripts/gpu_eval.sh's eval_all.json ({task: that task's eval.json}) reads as one eval of all its tasks."""
    import json

    from train.evaluate import summarize
    from train.paired import eval_outcomes, first_eval_tasks

    one = lambda task, reached: {"evals": [{"tasks": {task: {"none": summarize(np.array(reached), ["grasp"], {})}}}]}
    path = tmp_path / "eval_all.json"
    path.write_text(json.dumps({"stamp": one("stamp", [[1], [0]]), "pick_place": one("pick_place", [[0], [0]])}))
    assert sorted(first_eval_tasks(str(path))) == ["pick_place", "stamp"]
    # scripts/gpu_practitioner.sh adds the row's servo-gain test beside the tasks: not a task
    with_servo = tmp_path / "eval_servo.json"
    with_servo.write_text(json.dumps({**json.loads(path.read_text()), "servo_gain": {"rows": []}}))
    assert sorted(first_eval_tasks(str(with_servo))) == ["pick_place", "stamp"]
    out = eval_outcomes(str(path))
    np.testing.assert_array_equal(out[("stamp", "none", "grasp")], [True, False])
    np.testing.assert_array_equal(out[("pick_place", "none", "grasp")], [False, False])
    (tmp_path / "bad.json").write_text(json.dumps({"stamp": {"rows": []}}))
    with pytest.raises(ValueError, match="eval_all"):
        first_eval_tasks(str(tmp_path / "bad.json"))


def test_evals_under_different_physics_revisions_are_not_paired_unless_asked(tmp_path, capsys):
    import json

    from train.evaluate import summarize
    from train.paired import main, physics_mismatch

    summ = summarize(np.array([[1, 1], [1, 0], [0, 1]]), ["grasp", "place"], {})
    paths = {}
    for name, rev in (("r0", 0), ("r1", 1), ("old", None)):  # None: an eval from before the revision was recorded
        s = {**summ, **({} if rev is None else {"physics": rev})}
        paths[name] = tmp_path / f"{name}.json"
        paths[name].write_text(json.dumps({"evals": [{"tasks": {"pick_place": {"none": s}, "stamp": {"none": summ}}}]}))
    assert physics_mismatch({"pick_place": 0, "stamp": None}, {"pick_place": 1, "stamp": 0}) == {"pick_place": (0, 1)}
    with pytest.raises(SystemExit, match=r"pick_place \(revision 1 in A, 0 in B\)"):
        main([str(paths["r1"]), str(paths["r0"])])
    assert main([str(paths["r1"]), str(paths["r0"]), "--across-physics", "--json", str(tmp_path / "d.json")]) == 0
    assert "across its physics revisions 1 (A) and 0 (B)" in capsys.readouterr().out
    assert json.loads((tmp_path / "d.json").read_text())["across_physics"] == {"pick_place": [1, 0]}
    assert main([str(paths["r1"]), str(paths["old"])]) == 0  # an unrecorded revision is not known to differ
    assert main([str(paths["r1"]), str(paths["r1"])]) == 0


def test_an_eval_summary_records_its_task_physics_revision():
    import envs_mjx.tasks as tasks_lib
    from train.evaluate import evaluate_task

    class Env:  # what evaluate_task reads of an env
        stage_names = ("grasp", "place")
        spec = tasks_lib.get("pick_place")

    def rollout(params, keys, resets, keep):
        n = keys.shape[0]
        return np.ones((n, 2), bool), {"contact": np.zeros(n)}

    from train.evaluate import EvalConfig
    out = evaluate_task(rollout, None, Env(), 0, EvalConfig(episodes=3, batch=3), {"none": 0.0})
    assert out["none"]["physics"] == tasks_lib.get("pick_place").physics == 1
    assert out["none"]["stages_reached"] == [2, 2, 2]
