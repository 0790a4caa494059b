"""Every CLI argument is checked before any work (issue 14): a bad one exits at once with a message naming the
flag, the value and what is allowed, and leaves no run folder behind."""
import json
import os
import re

import pytest

from envs_mjx import demo_check
from train import main as cli


@pytest.fixture
def demos(tmp_path):
    """A demo folder as far as the checks look: a manifest listing its tasks."""
    root = tmp_path / "demos"
    root.mkdir()
    (root / "manifest.json").write_text(json.dumps({"tasks": ["stamp", "pick_place"], "shards": []}))
    return str(root)


def fails(capsys, argv, message):
    with pytest.raises(SystemExit) as e:
        cli.parse_args(argv)
    assert e.value.code == 2  # argparse's usage error
    err = capsys.readouterr().err
    assert message in err, err
    return err


@pytest.mark.parametrize("argv, message", [
    (["pretrain", "--steps", "0"], "--steps 0: expected an integer >= 1"),  # used to print "done", no checkpoint
    (["pretrain", "--batch", "0"], "--batch 0: expected an integer >= 1"),  # used to be an IndexError after 16 s
    (["all", "--pretrain-steps", "-1"], "--pretrain-steps -1: expected an integer >= 1"),
    (["eval", "--episodes", "0"], "--episodes 0: expected an integer >= 1"),  # used to be a ZeroDivisionError
    (["eval", "--episodes", "-3"], "--episodes -3: expected an integer >= 1"),  # used to be an MLIRError
    (["eval", "--eval-batch", "0"], "--eval-batch 0: expected an integer >= 1"),
    (["eval", "--exec-steps", "0"], "--exec-steps 0: expected an integer >= 1"),
    (["eval", "--temporal-ensemble", "0.01"], "--temporal-ensemble re-plans every control step: pass --exec-steps 1"),
    (["eval", "--temporal-ensemble", "-1", "--exec-steps", "1"], "--temporal-ensemble -1.0: expected a finite number"),
    (["eval", "--exec-steps-held", "-1"], "--exec-steps-held -1: expected an integer >= 0"),
    (["eval", "--samples", "0"], "--samples 0: expected an integer >= 1"),
    (["eval", "--exec-steps", "1", "--temporal-ensemble", "0.01", "--exec-steps-held", "2"],
     "--temporal-ensemble and --exec-steps-held are two chunk schedules"),
    (["all", "--demo-episodes", "0"], "--demo-episodes 0: expected an integer >= 1"),
    (["all", "--seed", "-1"], "--seed -1: expected an integer >= 0"),
    (["all", "--lr", "nan"], "--lr nan: expected a finite number > 0"),
    (["all", "--max-minutes", "0"], "--max-minutes 0.0: expected a finite number > 0"),
    (["all", "--ema", "1"], "--ema 1.0: expected a finite number in [0, 1)"),
    (["all", "--state-dropout", "-0.1"], "--state-dropout -0.1: expected a finite number in [0, 1)"),
    (["eval", "--variant", "Ex9"], "--variant: variant 'Ex9': expected one of"),  # used to be a traceback
    (["all", "--variant", "Ex9"], "--variant: variant 'Ex9'"),  # used to run demos and pretraining first
    (["all", "--config", "huge"], "--config 'huge': expected one of go1, sim, sim_small"),  # not "--set: ..."
    (["all", "--set", "chunk=0"], "--set: chunk=0: expected an integer >= 1"),
    (["all", "--set", "chunk=x"], "--set: chunk=x: chunk expects an integer, got 'x'"),
    (["all", "--set", "widht=3"], "--set: widht=3: no model config field 'widht'"),
    (["all", "--tasks", "stampp"], "--tasks stampp: unknown task; expected some of stamp, "),
    (["eval", "--eval-tasks", "stamp", "nope"], "--eval-tasks nope: unknown task"),
    (["all", "--devices", "64"], "--devices 64: only "),
    (["pretrain", "--plain", "--action-norm", "chunk_step"], "--action-norm chunk_step normalizes relative chunks"),
])
def test_bad_arguments_exit_at_once_naming_the_flag(capsys, tmp_path, argv, message):
    run = str(tmp_path / "run")
    fails(capsys, argv + ["--run", run], message)
    assert not os.path.exists(run)


def test_bad_paths_exit_at_once(capsys, tmp_path, demos):
    run = str(tmp_path / "run")
    fails(capsys, ["pretrain", "--run", run, "--demos", str(tmp_path / "missing")], "no manifest.json there")
    fails(capsys, ["pretrain", "--run", run], f"demo folder {run}/demos: no manifest.json there")
    fails(capsys, ["pretrain", "--run", run, "--demos", demos, "--tasks", "open_drawer"],
          f"--tasks open_drawer: not in the demos of {demos} (tasks: stamp, pick_place)")
    afile = tmp_path / "afile"
    afile.write_text("x")
    fails(capsys, ["eval", "--run", str(afile)], f"--run {afile}: exists and is not a folder")
    fails(capsys, ["demos", "--run", run, "--demos", str(afile)], f"--demos {afile}: not a folder the demos can be")
    fails(capsys, ["finetune", "--run", run, "--demos", demos], "finetune: no ")
    fails(capsys, ["finetune", "--run", run, "--demos", demos, "--init", str(tmp_path)], "--init ")
    fails(capsys, ["eval", "--run", run, "--models", "nothere"], "--models nothere: neither a folder under --run")
    fails(capsys, ["eval", "--run", run], "--models finetune_Ex3: neither")  # the default model is not there yet
    assert not os.path.exists(run)


def test_a_failing_call_leaves_no_run_folder(tmp_path, demos):
    """An error after the checks (here: an unreadable init checkpoint) makes no run folder either."""
    init = tmp_path / "init" / "ckpt" / "step_0000001"
    init.mkdir(parents=True)
    (init / "meta.json").write_text("{")
    run = str(tmp_path / "run")
    from train.checkpoint import CheckpointError
    with pytest.raises(CheckpointError, match="cannot read meta.json"):
        cli.main(["finetune", "--run", run, "--demos", demos, "--tasks", "stamp", "--init", str(tmp_path / "init"),
                  "--compile-cache", "", "--no-progress"])
    assert not os.path.exists(run)


@pytest.mark.parametrize("argv, message", [
    (["--episodes", "0"], "--episodes 0: expected an integer >= 1"),  # used to be a range() error
    (["--chunk", "0"], "--chunk 0: expected an integer >= 1"),
    (["--video", "-1"], "--video -1: expected an integer >= 0"),
])
def test_demo_check_arguments_are_checked(capsys, argv, message):
    with pytest.raises(SystemExit):
        demo_check.main(["--task", "stamp", *argv])
    assert message in capsys.readouterr().err


def test_train_and_eval_configs_check_their_ranges():
    from train.config import TrainConfig
    from train.evaluate import EvalConfig
    for kw, message in ((dict(steps=0), "steps=0: expected an integer >= 1"),
                        (dict(batch_size=0), "batch_size=0: expected an integer >= 1"),
                        (dict(lr=float("nan")), "lr=nan: expected a finite number > 0"),
                        (dict(b2=1.5), r"b2=1.5: expected a finite number in \(0, 1\)")):
        with pytest.raises(ValueError, match=message):
            TrainConfig(**kw)
    for kw, message in ((dict(episodes=0), "episodes=0: expected an integer >= 1"),
                        (dict(batch=0), "batch=0: expected an integer >= 1"),
                        (dict(dropout_p=2.0), r"dropout_p=2.0: expected a probability in \[0, 1\]")):
        with pytest.raises(ValueError, match=message):
            EvalConfig(**kw)


def test_every_row_of_docs_reliability_names_an_existing_test():
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    text = open(os.path.join(root, "docs", "reliability.md")).read().split("## Cases", 1)[1]
    rows = [line for line in text.splitlines() if line.startswith("| ") and "---" not in line][1:]
    assert len(rows) >= 30
    for row in rows:
        refs = re.findall(r"`(test_bad_input_\w+\.py)::(\w+)`", row)
        assert refs, f"row without a tests/test_bad_input_*.py test: {row}"
        for file, name in refs:
            assert f"def {name}(" in open(os.path.join(root, "tests", file)).read(), f"{file}::{name} missing"
