"""The eval's summary figure: success per sub-stage with Wilson CIs, one bar colour per model (and touch mode),
a panel per task; written as summary.png beside eval.json; empty or malformed input is a clear error."""
import json

import pytest

from train import eval_figure
from train.report import write_results
from train.wilson import wilson_interval


def summary(names, successes, n=8):
    return {"stages": [{"name": s, "successes": k, "episodes": n, "rate": k / n, "ci95": list(wilson_interval(k, n))}
                       for s, k in zip(names, successes)], "gate_on": 0.1, "gate_agrees": 0.9, "contact": 0.2}


def fake_evals():
    return [{"label": "finetune_Ex3 (Ex3)", "variant": "Ex3",
             "tasks": {"stamp": {"with": summary(["grasp", "stamp", "place"], [6, 4, 3]),
                                 "zeros": summary(["grasp", "stamp", "place"], [5, 2, 1])},
                       "pick_place": {"with": summary(["grasp", "place"], [7, 5])}}},
            {"label": "pretrain (Ex0)", "variant": "Ex0",
             "tasks": {"stamp": {"none": summary(["grasp", "stamp", "place"], [4, 1, 0])}}}]


def is_png(path):
    from PIL import Image
    data = path.read_bytes()
    assert len(data) > 1000 and data[:8] == b"\x89PNG\r\n\x1a\n"
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        return im.size


def test_the_cli_draws_an_eval_json_into_a_png(tmp_path):
    js, _ = write_results(str(tmp_path / "eval"), fake_evals(), {"seed": 0})
    assert eval_figure.main([js]) == 0  # default: summary.png beside eval.json
    w, h = is_png(tmp_path / "eval" / "summary.png")
    assert w > 400 and h > 200
    out = tmp_path / "elsewhere" / "fig.png"
    eval_figure.main([js, "--out", str(out)])
    is_png(out)


def test_one_series_per_model_and_touch_mode_and_tasks_in_order():
    tasks, series = eval_figure._series(fake_evals())
    assert tasks == ["stamp", "pick_place"]
    assert [label for label, _ in series] == ["finetune_Ex3 (Ex3) / touch: with", "finetune_Ex3 (Ex3) / touch: zeros",
                                             "pretrain (Ex0) / touch: none"]
    _, single = eval_figure._series([{"label": "m", "tasks": {"stamp": {"none": summary(["grasp"], [1])}}}])
    assert [label for label, _ in single] == ["m"]  # one mode per model: no touch suffix


def test_empty_or_malformed_input_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(ValueError, match="no evaluations"):
        eval_figure.summary_figure([], str(tmp_path / "x.png"))
    with pytest.raises(ValueError, match="empty"):
        eval_figure.summary_figure([{"label": "m", "tasks": {}}], str(tmp_path / "x.png"))
    empty = tmp_path / "eval.json"
    empty.write_text(json.dumps({"meta": {}, "evals": []}))
    with pytest.raises(SystemExit) as err:
        eval_figure.main([str(empty)])
    assert err.value.code == 2 and "no evaluations" in capsys.readouterr().err
    with pytest.raises(ValueError, match="no such file"):
        eval_figure.figure_of_file(str(tmp_path / "missing.json"))
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="not JSON"):
        eval_figure.figure_of_file(str(tmp_path / "bad.json"))
    (tmp_path / "other.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="not an eval.json"):
        eval_figure.figure_of_file(str(tmp_path / "other.json"))
    assert not (tmp_path / "x.png").exists() and not (tmp_path / "summary.png").exists()


def _faked_closed_loop(monkeypatch, calls: list, image_size=lambda path: 32, made=None):
    """train.closed_loop with the sim and the model faked; `calls` gets (task, task_index) per evaluate_task;
    `image_size(path)` the model's camera size; `made` (a list) gets (task, image_size) per env made."""
    import types

    import train.closed_loop as closed_loop

    def load(path):
        cfg = types.SimpleNamespace(variant="Ex0", name="sim_small", image_size=image_size(path), tactile_mode="none",
                                    keep_state_in_contact=False)
        return types.SimpleNamespace(cfg=cfg, meta={"step": 1, "sha256": "0"}, stats=None, params=None, compute=None)

    def make(task, **kw):
        if made is not None:
            made.append((task, kw["image_size"]))
        return task
    monkeypatch.setattr(closed_loop, "load_policy", load)
    monkeypatch.setattr(closed_loop, "touch_modes", lambda cfg, ecfg: {"none": None})
    monkeypatch.setattr(closed_loop.envs_mjx, "make", make)
    monkeypatch.setattr(closed_loop, "make_rollout", lambda *a, **kw: None)

    def evaluate_task(rollout, params, env, task_index, ecfg, modes, progress=None):
        calls.append((env, task_index))
        return {"none": summary(["grasp", "place"], [3, 1])}
    monkeypatch.setattr(closed_loop, "evaluate_task", evaluate_task)
    return closed_loop


def test_every_eval_writes_its_summary_figure(tmp_path, monkeypatch):
    """train.closed_loop.evaluate_models (the eval stage) leaves summary.png beside eval.json (sim and model faked)."""
    from train.evaluate import EvalConfig
    closed_loop = _faked_closed_loop(monkeypatch, [])
    out = tmp_path / "eval"
    closed_loop.evaluate_models([str(tmp_path / "model")], ["pick_place"], EvalConfig(episodes=8, batch=8), str(out),
                                progress=False)
    assert (out / "eval.json").exists()
    is_png(out / "summary.png")


def test_a_tasks_eval_episodes_do_not_depend_on_the_task_list(tmp_path, monkeypatch):
    """pick_place gets the same episodes (reset-key salt) evaluated alone or after stamp; demo-key resets (the
    memorize rung) are salted by the registry task id, as envs_mjx.generate salts them."""
    from envs_mjx.tasks import task_id
    from train.evaluate import EvalConfig
    calls = []
    closed_loop = _faked_closed_loop(monkeypatch, calls)
    for i, tasks in enumerate((["pick_place"], ["stamp", "pick_place"])):
        closed_loop.evaluate_models(["m"], tasks, EvalConfig(episodes=8, batch=8), str(tmp_path / f"e{i}"),
                                    progress=False)
    salts = [s for task, s in calls if task == "pick_place"]
    assert len(salts) == 2 and salts[0] == salts[1]
    calls.clear()
    closed_loop.evaluate_models(["m"], ["stamp", "pick_place"], EvalConfig(episodes=8, batch=8, demo_seed=0),
                                str(tmp_path / "demo"), progress=False)
    assert calls == [("stamp", task_id("stamp")), ("pick_place", task_id("pick_place"))]


def test_each_model_is_evaluated_on_images_of_its_own_size(tmp_path, monkeypatch):
    """Models of 32 and 64 px in one eval: each task's env is made once per camera size, each model on its own."""
    from train.evaluate import EvalConfig
    made = []
    closed_loop = _faked_closed_loop(monkeypatch, [], image_size=lambda path: 64 if "px64" in path else 32, made=made)
    closed_loop.evaluate_models(["a", "px64", "b"], ["stamp", "pick_place"], EvalConfig(episodes=8, batch=8),
                                str(tmp_path / "e"), progress=False)
    assert made == [("stamp", 32), ("stamp", 64), ("pick_place", 32), ("pick_place", 64)]
