"""`python -m train.paper` without training: the plans of the tables, resuming, finished cells found again, and the
table writer on fake results (the paper's numbers next to ours, paired comparisons, docs / CSV / JSON / figures)."""
import csv
import json
import os
import shutil
import types

import numpy as np
import pytest

from train import checkpoint, paper, paper_report
from train.paper_tables import TABLE1, TABLE2, TABLE3, TABLES, Condition, Model


def test_each_table_plans_its_rows_models_and_cells():
    jobs = paper.plan("table1", [0, 1, 2])
    trains = [j for j in jobs if j.kind == "train"]
    assert [j.kind for j in jobs[:2]] == ["demos", "pretrain"]
    # every row of Table 1 is a headline row: Ex0, Ex3, Ex3 keeping the state token and both baselines x 3 seeds; the
    # grasped-start rows reuse those fine-tunes
    assert sorted((j.model.name, j.seed) for j in trains) == sorted(
        [(f"finetune_{v}", s) for s in range(3) for v in ("Ex0", "Ex3", "Ex3_keep_state")]
        + [(f"baseline_{v}", s) for s in range(3) for v in ("VTLA", "RDP")])
    evals = [j for j in jobs if j.kind == "eval"]
    # x 3 seeds x 4 tasks: Ex0, Ex3, keep-state home, Ex0 grasped, keep-state grasped, VTLA, RDP, Ex3 grasped, Ex3
    # and keep-state with touch zeroed, grasped
    assert len(evals) == len(set(evals)) == 10 * 3 * 4
    for i, job in enumerate(jobs):  # every cell after its model's training
        if job.kind == "eval":
            assert any(j.kind == "train" and (j.model, j.seed) == (job.model, job.seed) for j in jobs[:i])
    assert {j.condition for j in evals if j.model.variant == "VTLA"} == {Condition(start="grasped")}
    t2 = [j for j in paper.plan("table2", [0, 1, 2]) if j.kind == "eval"]
    assert len(t2) == 3 * 3 * 3 + 3 * 3  # Ex0, Ex3 w/ and w/o touch x 3 seeds; dropout, noise, keep-state once
    assert {j.condition.sensor_noise for j in t2} == {0.0, 0.5}
    t3 = paper.plan("table3", [0])
    assert {j.model.variant for j in t3 if j.kind == "train"} == {f"Ex{i}" for i in range(8)}
    f3 = [j for j in paper.plan("fig3", [4]) if j.kind == "fig3"]
    assert {(j.model.variant, j.model.tag, j.seed) for j in f3} == \
        {("Ex0", "", 4), ("Ex1", "", 4), ("Ex3", "", 4), ("Ex3", "keep_state", 4)} and len(f3) == 16


def test_paper_numbers_are_transcribed_whole():
    for name, table in TABLES.items():
        for values in table.paper.values():
            for task in table.tasks:
                v = values[task]
                if table.columns == "stages":
                    assert len(v) == {"unzip_bag": 4, "stamp": 3, "wipe_vase": 4, "unscrew_lid": 3}[task]
                else:
                    assert 0 <= v <= 1
    assert TABLE1.paper["AT-VLA"]["wipe_vase"][-1] == 0.67 and TABLE3.paper["Ex7"]["avg"] == 0.40
    assert TABLE2.paper["AT-VLA w/"]["stamp"] == 0.46


class FakeRunner:
    def __init__(self, cost=10.0):
        self.finished, self.calls, self.now, self.cost = set(), [], 0.0, cost

    def clock(self):
        return self.now

    def done(self, job):
        return job in self.finished

    def run(self, job, left):
        self.calls.append(job)
        self.now += self.cost if job.kind != "train" else 5 * self.cost
        self.finished.add(job)


def test_execute_stops_in_time_and_resumes_where_it_stopped():
    jobs = paper.plan("table3", [0])
    runner = FakeRunner(cost=60.0)  # an eval takes a minute, a training stage five
    assert not paper.execute(jobs, runner, max_minutes=30, clock=runner.clock, log=lambda *_: None)
    first = list(runner.calls)
    assert 0 < len(first) < len(jobs) and runner.now <= 30 * 60
    runner.now = 0.0
    assert paper.execute(jobs, runner, clock=runner.clock, log=lambda *_: None)
    assert not set(first) & set(runner.calls[len(first):])  # nothing done twice
    assert runner.calls == [j for j in jobs]
    before = len(runner.calls)
    assert paper.execute(jobs, runner, clock=runner.clock, log=lambda *_: None) and len(runner.calls) == before


def test_shards_split_the_work_whole_and_once():
    jobs = paper.plan("table2", [0, 1, 2])
    for stage in ("train", "eval"):
        shards = [paper.select(jobs, stage, (k, 3)) for k in range(3)]
        for part in shards:
            assert [j.kind for j in part[:2]] == ["demos", "pretrain"]  # every shard can check they are done
            assert {j.kind for j in part[2:]} <= ({"train"} if stage == "train" else {"eval"})
        work = [j for part in shards for j in part[2:]]
        assert len(work) == len(set(work)) == sum(j.kind == stage for j in jobs)  # each job in exactly one shard
    evals = [paper.select(jobs, "eval", (k, 3))[2:] for k in range(3)]
    assert max(map(len, evals)) - min(map(len, evals)) <= len(evals[0]) // 2 + 1
    assert paper.select(jobs, "demos") == jobs[:2]
    assert paper.select(jobs) == jobs  # one process keeps the plan's order
    assert paper.select(jobs, None, (0, 2))[2:3] == [j for j in jobs if j.kind == "train"][:1]
    with pytest.raises(SystemExit):
        paper.parse_args(["table2", "--shard", "3/3"])
    assert paper.parse_args(["table2", "--shard", "1/4"]).shard == (1, 4)


def _fake_stage(run, model, seed, step):
    ckpt = os.path.join(run, f"seed{seed}", model, "ckpt")
    checkpoint.save(ckpt, step, {"w": np.arange(3.0, dtype=np.float32) + seed}, {"note": "fake"})


def test_runner_finds_finished_stages_and_cells(tmp_path):
    run = str(tmp_path / "run")
    args = paper.parse_args(["table1", "--run", run, "--finetune-steps", "5", "--episodes", "8"])
    runner = paper.Runner(args)
    ex3 = Model("finetune", "Ex3")
    train, cell = paper.Job("train", ex3, 0), paper.Job("eval", ex3, 0, "stamp", Condition())
    assert not runner.done(train) and not runner.done(cell) and runner.load(cell) is None
    _fake_stage(run, "finetune_Ex3", 0, 3)
    assert not runner.done(train)  # 3 of 5 steps: resumes
    with pytest.raises(RuntimeError, match="has not reached 5 steps"):
        runner._policy(cell)  # no cell from a model trained part way
    _fake_stage(run, "finetune_Ex3", 0, 5)
    assert runner.done(train) and not runner.done(cell)
    meta = checkpoint.read_meta(checkpoint.latest(os.path.join(run, "seed0", "finetune_Ex3", "ckpt")))
    assert paper.evaluated(types.SimpleNamespace(meta=meta)) == {"step": 5, "sha256": meta["sha256"]}  # in the cell
    runner._write(cell, {"reached": [[1, 0, 0]] * 8, "stage_names": ["grasp", "stamp", "place"], "seed": 0})
    assert runner.done(cell) and runner.load(cell)["seed"] == 0
    assert os.path.basename(runner.result_path(cell)).startswith("finetune_Ex3_s0_stamp_home_with_")
    for flags in (["--episodes", "9"], ["--finetune-steps", "6"], ["--batch", "7"], ["--demo-episodes", "3"],
                  ["--train-args", "--ema 0"]):  # other eval settings, or another recipe: another cell
        other = paper.Runner(paper.parse_args(["table1", "--run", run, "--finetune-steps", "5", "--episodes", "8",
                                               *flags]))
        assert not other.done(cell), flags
    # the same recipe trained elsewhere (another machine rounds differently: other weights), or no checkpoint here at
    # all (a fresh clone with the cells of docs/data/paper): the cell is the recipe's, and it is found
    clone = str(tmp_path / "clone")
    os.makedirs(os.path.join(clone, "cells"))
    shutil.copy(runner.result_path(cell), os.path.join(clone, "cells"))
    there = paper.Runner(paper.parse_args(["table1", "--run", clone, "--finetune-steps", "5", "--episodes", "8"]))
    assert not there.trained(ex3, 0) and there.done(cell) and there.load(cell)["seed"] == 0
    assert not there.done(paper.Job("eval", ex3, 1, "stamp", Condition()))  # seed 1: not evaluated


def test_a_model_with_overrides_trains_apart_with_its_set(tmp_path):
    """Ex3 with keep_state_in_contact (a row beyond the paper) gets its own stage folder, cells and `--set`, so it
    never reuses the plain Ex3's checkpoint; a model with overrides and no tag (or a tag and none) is refused."""
    from train.paper_tables import EX3_KEEP_STATE, TABLE2
    run = str(tmp_path / "run")
    os.makedirs(run)
    runner = paper.Runner(paper.parse_args(["table2", "--run", run, "--finetune-steps", "5", "--pretrained", run]))
    plain = Model("finetune", "Ex3")
    assert runner.stage_dir(EX3_KEEP_STATE, 1) == os.path.join(run, "seed1", "keep_state", "finetune_Ex3")
    assert runner.stage_dir(plain, 1) == os.path.join(run, "seed1", "finetune_Ex3")
    _fake_stage(run, "finetune_Ex3", 0, 5)
    assert runner.done(paper.Job("train", plain, 0)) and not runner.done(paper.Job("train", EX3_KEEP_STATE, 0))
    calls = []
    runner._main = lambda argv, seconds_left: calls.append(argv)
    runner.demo_tasks = lambda: ["stamp"]
    runner._train(paper.Job("train", EX3_KEEP_STATE, 0), None)
    argv = calls[0]
    assert argv[argv.index("--run") + 1] == os.path.join(run, "seed0", "keep_state")
    assert argv[argv.index("--set") + 1] == "keep_state_in_contact=true" and argv[argv.index("--variant") + 1] == "Ex3"
    assert "Ex3+state" in {r.key for r in TABLE2.rows} and ("Ex3+state", "Ex3") in TABLE2.comparisons
    for bad in (dict(sets=("x=1",)), dict(tag="t")):
        with pytest.raises(ValueError, match="go together"):
            Model("finetune", "Ex3", **bad)


def fake_cells(table, rates: dict, episodes=40, seeds=(0,), seed=0):
    """{(row, task): records}: each stage of row r on task t reached by the first round(rate * N) episodes."""
    cells = {}
    for (row, task), per_stage in rates.items():
        n_seeds = len(seeds) if next(r for r in table.rows if r.key == row).headline else 1
        records = []
        for s in range(n_seeds):
            reached = np.zeros((episodes, len(per_stage)), int)
            for j, r in enumerate(per_stage):
                reached[: int(round(r * episodes)) + (s if j == len(per_stage) - 1 else 0), j] = 1
            records.append({"seed": s, "stage_names": [f"s{j}" for j in range(len(per_stage))],
                            "reached": reached.tolist()})
        cells[(row, task)] = records
    return cells


def test_table1_writer_on_fake_results(tmp_path):
    rates = {("Ex0", "stamp"): [1.0, 0.5, 0.2], ("Ex3", "stamp"): [1.0, 0.75, 0.5],
             ("VTLA", "stamp"): [1.0, 0.5, 0.25], ("Ex0", "unscrew_lid"): [1.0, 0.9, 0.25]}
    cells = fake_cells(TABLE1, rates, seeds=(0, 1, 2))
    cells[("Ex0", "unscrew_lid")] = cells[("Ex0", "unscrew_lid")][:1]  # a headline row with 1 of its 3 seeds so far
    cells[("VTLA", "stamp")] = cells[("VTLA", "stamp")][:1]  # a baseline with 1 of its 3 seeds so far
    record = paper_report.aggregate(TABLE1, cells, {"episodes": 40, paper_report.SEEDS_KEY: [0, 1, 2]})
    rows = {r["key"]: r for r in record["rows"]}
    assert (rows["Ex0"]["planned_seeds"], rows["VTLA"]["planned_seeds"], rows["pi0.5"]["planned_seeds"]) == (3, 3, 1)
    ex3 = rows["Ex3"]["tasks"]["stamp"]
    assert [s["ours"]["rate"] for s in ex3] == pytest.approx([1.0, 0.75, (20 + 21 + 22) / 120])
    assert ex3[1]["ours"]["seeds"] == 3 and ex3[2]["ours"]["seed_std"] == pytest.approx(np.std([20, 21, 22], ddof=1) / 40)
    assert [s["paper"] for s in ex3] == [0.90, 0.87, 0.46]
    assert rows["VTLA"]["tasks"]["stamp"][0]["scripted"] and not rows["VTLA"]["tasks"]["stamp"][1]["scripted"]
    assert rows["Ex3"]["tasks"]["unzip_bag"][0]["ours"] is None  # pending
    assert rows["pi0.5"]["tasks"]["stamp"][1]["paper"] == 0.53
    comps = {(c["a"], c["b"], c["stage"]): c for c in record["comparisons"]}
    d = comps[("Ex3", "Ex0", "s1")]
    assert d["diff"] == pytest.approx(0.25) and d["a_only"] == 30 and d["b_only"] == 0 and d["p_mcnemar"] < 1e-6
    assert d["paper_diff"] == pytest.approx(0.87 - 0.80)
    assert ("Ex3", "VTLA", "s1") in comps and ("Ex3", "VTLA", "s0") not in comps  # VTLA's grasp was scripted
    assert ("Ex3@grasped", "VTLA", "s1") not in comps  # Ex3@grasped not evaluated yet
    paths = paper_report.write_table(record, str(tmp_path / "paper.md"), str(tmp_path / "data"), str(tmp_path / "img"),
                                     "python -m train.paper table1")
    text = open(paths["doc"]).read()
    assert "<!-- paper:table1 -->" in text and "0.75 [" in text and "· 0.87" in text and "pending" in text
    assert "(1.00 scripted)" in text
    assert text.count("(1 of 3 seeds)") == 3 + 2  # Ex0's unscrew_lid stages; VTLA's stamp and place (its grasp scripted)
    assert os.path.getsize(paths["figure"]) > 1000
    saved = json.load(open(paths["json"]))
    assert saved["rows"][2]["key"] == "Ex3" and len(saved["comparisons"]) == len(record["comparisons"])
    lines = list(csv.DictReader(open(paths["csv"])))
    assert len(lines) == sum(len(TABLE1.paper["GO-1"][t]) for t in TABLE1.tasks) * len(TABLE1.rows)
    assert {(x["row"], x["stage"], x["paper"]) for x in lines if x["task"] == "stamp"} >= {("Ex3", "s1", "0.87")}


def test_sections_are_rewritten_in_place_and_notes_are_kept(tmp_path):
    doc = str(tmp_path / "paper.md")
    record = paper_report.aggregate(TABLE3, fake_cells(TABLE3, {("Ex0", t): [0.5] * 3 for t in ("stamp",)}),
                                    {"episodes": 40})
    paper_report.write_table(record, doc, str(tmp_path / "d"), str(tmp_path / "i"), "cmd3")
    paper_report.upsert_section(doc, "table1", "## one\n\n" + paper_report.notes_block("table1"))
    text = open(doc).read().replace("_Where we agree with the paper, where we don't, and why: to write from the numbers "
                                    "above (this block is kept when the section is rewritten)._", "OUR NOTES", 1)
    open(doc, "w").write(text)
    paper_report.upsert_section(doc, "table1", "## two\n\n" + paper_report.notes_block("table1"))
    text = open(doc).read()
    assert text.startswith("# The paper's tables") and text.count("<!-- paper:table1 -->") == 1
    assert "## two" in text and "## one" not in text and "OUR NOTES" in text
    assert text.index("<!-- paper:table1 -->") < text.index("<!-- paper:table3 -->")  # the tables' order
    assert "Ex0 stamp entry is 0.33" in text  # the paper's own inconsistency, noted next to its numbers


def test_overall_tables_average_and_compare_over_tasks(tmp_path):
    rates = {(row, task): [0.9, r] for row, r in (("Ex0", 0.2), ("Ex3", 0.6), ("Ex3-zeros", 0.3))
             for task in TABLE2.tasks}
    record = paper_report.aggregate(TABLE2, fake_cells(TABLE2, rates, episodes=50), {"episodes": 50})
    rows = {r["key"]: r for r in record["rows"]}
    assert rows["Ex3"]["avg"]["ours"]["rate"] == pytest.approx(0.6) and rows["Ex3"]["avg"]["paper"] == 0.79
    avg = [c for c in record["comparisons"] if c["task"] == "avg" and (c["a"], c["b"]) == ("Ex3", "Ex3-zeros")][0]
    assert avg["diff"] == pytest.approx(0.3) and avg["episodes"] == 150 and avg["paper_diff"] == pytest.approx(0.09)
    text = paper_report.markdown(record)
    assert "AVG" in text and "Ex3 - Ex3-zeros | avg | overall | +0.30" in text


def test_write_only_command_writes_the_docs_from_finished_cells(tmp_path, capsys):
    run = str(tmp_path / "run")
    _fake_stage(run, "finetune_Ex0", 0, 5)
    out = [str(tmp_path / x) for x in ("paper.md", "data", "img")]
    argv = ["table3", "--run", run, "--finetune-steps", "5", "--seeds", "0", "--episodes", "10", "--doc", out[0],
            "--data", out[1], "--img", out[2]]
    runner = paper.Runner(paper.parse_args(["--write-only"] + argv))
    ex0 = Model("finetune", "Ex0")
    for task in TABLE3.tasks:
        runner._write(paper.Job("eval", ex0, 0, task, Condition(touch="none")),
                      {"seed": 0, "stage_names": ["a", "b"], "reached": [[1, 1]] * 3 + [[1, 0]] * 7})
    assert paper.main(["--write-only"] + argv) == 0
    rows = list(csv.DictReader(open(os.path.join(out[1], "table3.csv"))))
    ex0_rows = [r for r in rows if r["row"] == "Ex0"]
    assert [float(r["rate"]) for r in ex0_rows] == pytest.approx([0.3] * 5) and ex0_rows[-1]["task"] == "avg"
    assert all(r["rate"] == "" for r in rows if r["row"] == "Ex3")  # not trained: pending
    assert paper.main(["--plan"] + argv) == 0
    printed = capsys.readouterr().out
    assert "[done] eval finetune_Ex0 seed 0 on stamp" in printed and "[todo] train finetune_Ex3 seed 0" in printed


def _fake_measure(shares_by_query, phase_before, episodes):
    """A `measure` record of frames with given target shares per query (the other sets split the rest)."""
    from train import attention_mass as am
    f = len(episodes)
    before = np.asarray(phase_before, bool)
    ph = {"before": before, "during": ~before}
    per_frame = {"episode": list(episodes), "before": before.tolist(), "during": (~before).tolist(), "share": {},
                 "chance": {s: [0.1] * f for s in paper_report.SETS}}
    queries = {}
    for q, target in shares_by_query.items():
        target = np.asarray(target, float)
        shares = {"target": target, "head": target, "left_wrist": (1 - target) / 2, "right_wrist": (1 - target) / 2,
                  "text": np.zeros(f)}
        per_frame["share"][q] = {k: v.tolist() for k, v in shares.items()}
        queries[q] = am.summarize({k: {"share": v, "chance": np.full(f, 0.1)} for k, v in shares.items()}, ph,
                                  np.asarray(episodes))
    ex = {"images": np.zeros((3, 8, 8, 3), np.uint8).tolist(), "target": np.eye(2, dtype=bool)[None].repeat(3, 0).tolist(),
          "heat": {q: np.ones((3, 2, 2)).tolist() for q in shares_by_query}}
    return {"queries": queries, "per_frame": per_frame, "examples": {"before": ex, "during": ex}}


def test_fig3_writer_pools_tasks_and_pairs_frames(tmp_path):
    episodes, before = [0, 0, 1, 1], [True, False, True, False]
    results = {}
    for task in ("stamp", "unzip_bag"):
        results[("Ex0", task)] = _fake_measure({"state": [0.4, 0.4, 0.4, 0.4]}, before, episodes)
        results[("Ex1", task)] = _fake_measure({"tactile": [0.3, 0.1, 0.3, 0.1]}, before, episodes)
        results[("Ex3", task)] = _fake_measure({"state": [0.4, 0.4, 0.4, 0.4], "tactile": [0.4, 0.2, 0.4, 0.2],
                                                "gate": [0.4, 0.2, 0.4, 0.2]}, before, episodes)
    record = paper_report.fig3_aggregate(results, {"seed": 0})
    assert record["pooled"]["Ex1/tactile"]["during"]["target"]["mean"] == pytest.approx(0.1)
    assert record["pooled"]["Ex1/tactile"]["during"]["target"]["frames"] == 4  # two tasks x two frames
    comps = {(c["a"], c["b"], c["phase"]): c for c in record["comparisons"]}
    assert comps[("Ex1/tactile", "Ex0/state", "during")]["diff"] == pytest.approx(-0.3)
    assert comps[("Ex1/tactile", "Ex0/state", "during")]["ci95"] == pytest.approx([-0.3, -0.3])
    assert comps[("Ex3/tactile", "Ex3/state", "before")]["diff"] == pytest.approx(0.0)
    paths = paper_report.write_fig3(record, results, str(tmp_path / "paper.md"), str(tmp_path / "data"),
                                    str(tmp_path / "img"), "python -m train.paper fig3")
    assert all(os.path.getsize(p) > 1000 for p in paths["figures"])
    text = open(paths["doc"]).read()
    assert "Ex1/tactile - Ex0/state | during | -0.300" in text


def test_runner_evaluates_a_cell_closed_loop_and_the_table_reads_it(tmp_path, monkeypatch):
    """The eval path end to end on CPU: a 2-step RDP baseline, a stand-in env from the grasped start, one cell."""
    import dataclasses as dc

    from test_paper_contact_phase import TINY, ToyEnv
    from train import sharding
    from train.config import TrainConfig
    from train.contact_phase import GraspedStart, train_baseline
    from train.normalization import NormStats
    from train.synthetic import write_synthetic_shards
    from train.trainer import LoadedPolicy

    run = str(tmp_path / "run")
    root = write_synthetic_shards(str(tmp_path / "demos"), tasks=("stamp", "wipe_vase"), episodes=3, horizon=12,
                                  n_stages=3)
    vanilla = dc.replace(TINY, variant="Ex0", max_text_tokens=16)
    stats = NormStats(*(np.zeros(14, np.float32) if i % 2 == 0 else np.ones(14, np.float32) for i in range(4)))
    init = LoadedPolicy(params=paper_policy_init(vanilla), cfg=vanilla, stats=stats, meta={})
    rdp = Model("baseline", "RDP")
    args = paper.parse_args(["table1", "--run", run, "--baseline-steps", "2", "--episodes", "4", "--eval-batch", "2",
                             "--exec-steps", "2", "--compile-cache", "", "--seeds", "0"])
    runner = paper.Runner(args)
    train_baseline(runner.stage_dir(rdp, 0), "RDP", init, root, ("stamp", "wipe_vase"),
                   TrainConfig(steps=2, batch_size=4, warmup_steps=0), sharding.make_mesh(1), progress=False)
    assert runner.done(paper.Job("train", rdp, 0))
    monkeypatch.setattr(runner, "_env", lambda task, size, cond: GraspedStart(ToyEnv(TINY)))
    cell = paper.Job("eval", rdp, 0, "stamp", Condition(start="grasped"))
    runner.run(cell, None)
    saved = runner.load(cell)
    assert np.asarray(saved["reached"]).shape == (4, 3) and saved["stage_names"] == ["grasp", "stamp", "place"]
    record = paper_report.aggregate(TABLE1, paper.collect_cells(TABLE1, runner, [0]), {"episodes": 4})
    rdp_row = next(r for r in record["rows"] if r["key"] == "RDP")
    assert rdp_row["tasks"]["stamp"][1]["ours"]["trials"] == 4 and rdp_row["tasks"]["stamp"][0]["scripted"]
    monkeypatch.setattr(paper, "ROLLOUTS_KEPT", 1)  # a new task's rollout replaces the old one (memory is bounded)
    runner.run(paper.Job("eval", rdp, 0, "wipe_vase", Condition(start="grasped")), None)
    assert [k[1] for k in runner._rollouts] == ["wipe_vase"]


def paper_policy_init(cfg):
    import jax
    from train import policy
    return policy.init_params(jax.random.key(3), cfg)


def test_defaults_start_from_the_shipped_checkpoint_and_none_trains_one():
    from train.main import SHIPPED
    a = paper.parse_args(["table2"])
    assert os.path.abspath(a.pretrained) == SHIPPED and a.batch == paper.PAPER_SMALL_BATCH
    assert paper.parse_args(["table2", "--pretrained", "none"]).pretrained is None  # used to fail: "no such folder"
    assert paper.parse_args(["table2", "--config", "sim"]).pretrained is None


def test_a_row_trained_once_is_paired_with_that_seed_alone():
    # Ex3 (headline) has seeds 0 and 1, the dropout row (trained once) seed 0 only: the comparison uses seed 0 of
    # both, so the discordant counts are those of one seed's 50 episodes, not the dropout row's repeated twice
    rates = {(row, task): [0.9, r] for row, r in (("Ex3", 0.4), ("Ex3-dropout", 0.6)) for task in TABLE2.tasks}
    cells = fake_cells(TABLE2, rates, episodes=50, seeds=(0, 1))
    assert [r["seed"] for r in cells[("Ex3", "stamp")]] == [0, 1] and len(cells[("Ex3-dropout", "stamp")]) == 1
    comps = paper_report.compare(TABLE2, cells, {t: ["s0", "s1"] for t in TABLE2.tasks})
    c = [c for c in comps if (c["a"], c["b"], c["task"]) == ("Ex3-dropout", "Ex3", "stamp")][0]
    assert c["seeds_a"] == c["seeds_b"] == 1
    assert (c["a_only"], c["b_only"]) == (10, 0) and c["diff"] == pytest.approx(0.2)


def test_only_start_keeps_the_cells_of_one_start_and_their_trainings():
    jobs = paper.plan("table1", [0])
    grasped = paper.only_start(jobs, "grasped")
    cells = [j for j in grasped if j.kind == "eval"]
    assert cells and all(j.condition.start == "grasped" for j in cells)
    assert len(cells) == sum(j.kind == "eval" and j.condition.start == "grasped" for j in jobs)
    trained = {(j.model, j.seed) for j in grasped if j.kind == "train"}
    assert trained == {(j.model, j.seed) for j in cells}  # the keep-state model (home start only) is left out
    assert [j for j in grasped if j.kind in ("demos", "pretrain")] == [j for j in jobs if j.kind in ("demos", "pretrain")]


def test_a_cell_is_collected_with_the_seeds_evaluated_so_far():
    class Runner:
        def load(self, job):
            return {"seed": job.seed} if job.seed == 0 and job.task == "stamp" else None

    cells = paper.collect_cells(TABLE1, Runner(), [0, 1, 2])
    assert cells[("Ex0", "stamp")] == [{"seed": 0}] and cells[("VTLA", "stamp")] == [{"seed": 0}]
    assert ("Ex0", "unzip_bag") not in cells  # no seed evaluated: pending


def test_only_rows_keeps_the_named_rows_cells_and_their_trainings():
    jobs = paper.plan("table1", [0, 1, 2])
    kept = paper.only_rows(jobs, "table1", ["Ex0@grasped", "Ex3+state@grasped"])
    cells = [j for j in kept if j.kind == "eval"]
    assert len(cells) == 2 * 3 * 4 and all(j.condition.start == "grasped" for j in cells)
    assert {j.model.name for j in cells} == {"finetune_Ex0", "finetune_Ex3_keep_state"}
    assert {j.condition.touch for j in cells} == {"none", "with"}  # not the keep-state row with touch zeroed
    assert {(j.model.name, j.seed) for j in kept if j.kind == "train"} == {(j.model.name, j.seed) for j in cells}
    with pytest.raises(ValueError, match="not a measured row of table1.*Ex3@grasped"):
        paper.only_rows(jobs, "table1", ["Ex0@grasped", "pi0.5"])
    with pytest.raises(ValueError, match="fig3 has no rows"):
        paper.only_rows(paper.plan("fig3", [0]), "fig3", ["Ex3"])


def test_a_training_stage_with_rows_or_a_start_keeps_the_trainings_those_cells_need(capsys):
    # --rows and --start select cells, and a training is kept by the cells that need it: they filter the whole plan
    # before --stage drops the cells (filtered after, a `--stage train --rows ...` run had no cell left, so it trained
    # nothing and said that every cell was done)
    argv = ["table1", "--seeds", "0", "1", "--stage", "train", "--plan"]
    assert paper.main(argv + ["--start", "home", "--rows", "Ex0", "Ex3+state"], runner=FakeRunner()) == 0
    listed = capsys.readouterr().out.splitlines()
    trains = [line for line in listed if "] train " in line]
    assert len(trains) == 4 and all("finetune_Ex0 " in t or "finetune_Ex3_keep_state " in t for t in trains)
    assert not [line for line in listed if "] eval " in line]
    assert paper.main(argv + ["--start", "grasped"], runner=FakeRunner()) == 0
    assert any("] train " in line for line in capsys.readouterr().out.splitlines())


def test_a_training_whose_cells_are_all_done_is_not_run():
    jobs = paper.only_rows(paper.plan("table1", [0, 1]), "table1", ["Ex0"])
    runner = FakeRunner()
    runner.finished |= {j for j in jobs if j.kind == "eval" and j.seed == 0}  # seed 0's cells came from elsewhere
    kept = paper.without_idle_trainings(jobs, runner)
    assert [(j.model.name, j.seed) for j in kept if j.kind == "train"] == [("finetune_Ex0", 1)]
    assert [j for j in kept if j.kind != "train"] == [j for j in jobs if j.kind != "train"]


def test_a_revised_task_physics_gives_its_cells_new_keys_and_no_other(tmp_path, monkeypatch):
    import dataclasses
    import envs_mjx.tasks as tasks_lib
    runner = paper.Runner(paper.parse_args(["table2", "--run", str(tmp_path / "run"), "--finetune-steps", "5"]))
    ex0 = Model("finetune", "Ex0")
    cells = {t: paper.Job("eval", ex0, 0, t, Condition()) for t in ("pick_place", "stamp")}
    assert tasks_lib.get("pick_place").physics >= 1 and tasks_lib.get("stamp").physics >= 1
    before = {t: runner.result_path(j) for t, j in cells.items()}
    real_get = tasks_lib.get
    monkeypatch.setattr(tasks_lib, "get", lambda name: dataclasses.replace(
        real_get(name), physics=real_get(name).physics + (name == "pick_place")))
    after = {t: runner.result_path(j) for t, j in cells.items()}
    assert after["pick_place"] != before["pick_place"] and after["stamp"] == before["stamp"]


def test_demos_of_a_revised_physics_make_another_recipe(tmp_path, capsys):
    """A model trained on demos of a revised task's physics is another recipe: every one of its cells (any task) gets
    a new key; demos of no revised task keep the key of before; the manifest of the demo folder says which."""
    import envs_mjx.tasks as tasks_lib
    run = str(tmp_path / "run")
    ex0 = Model("finetune", "Ex0")
    cells = [paper.Job("eval", ex0, 0, t, Condition()) for t in ("pick_place", "open_drawer")]
    now = paper.Runner(paper.parse_args(["table2", "--run", run]))  # no demos yet: what `demos` would make now
    revised = {t: tasks_lib.get(t).physics for t in paper.ALL_TASKS if tasks_lib.get(t).physics}
    assert now.demo_physics == revised and now.recipe(ex0)["demo_physics"] == revised
    zeros = [f"{t}=0" for t in revised]
    before = paper.Runner(paper.parse_args(["table2", "--run", run, "--demo-physics", *zeros]))
    assert "demo_physics" not in before.recipe(ex0)
    assert all(now.result_path(j) != before.result_path(j) for j in cells)  # open_drawer's too: its model changed
    os.makedirs(os.path.join(run, "demos"))
    with open(os.path.join(run, "demos", "manifest.json"), "w") as f:
        json.dump({"tasks": list(paper.ALL_TASKS), "physics": {"stamp": 1}}, f)
    made = paper.Runner(paper.parse_args(["table2", "--run", run]))
    assert made.demo_physics == {"stamp": 1}
    for bad in (["nope=1"], ["stamp=-1"], ["stamp"]):
        with pytest.raises(SystemExit):
            paper.parse_args(["table2", "--run", run, "--demo-physics", *bad])
        assert "--demo-physics" in capsys.readouterr().err


def test_cells_are_keyed_by_the_pretrained_checkpoints_bytes(tmp_path):
    """A given --pretrained is named by its arrays' hash: the same path holding another checkpoint (the shipped one
    replaced) gives other cells, so a run never reuses cells of the weights it no longer starts from."""
    run, pre = str(tmp_path / "run"), str(tmp_path / "pre")
    cell = paper.Job("eval", Model("finetune", "Ex3"), 0, "stamp", Condition())

    def path_with(values):
        shutil.rmtree(pre, ignore_errors=True)
        checkpoint.save(os.path.join(pre, "ckpt"), 10, {"w": np.asarray(values, np.float32)}, {"note": "fake"})
        return paper.Runner(paper.parse_args(["table2", "--run", run, "--pretrained", pre])).result_path(cell)
    first = path_with([1.0, 2.0])
    assert path_with([1.0, 2.0]) == first  # the same bytes: the same cell
    assert path_with([1.0, 3.0]) != first
