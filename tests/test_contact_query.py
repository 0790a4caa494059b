"""The fine-tune's contact query (train.main `--contact-query`): the recipe keeps the state token in the gated
variants' query during contact (tactile + state), `tactile` is the paper's switch, and train.paper trains its
paper rows with the switch and its +state rows without it."""
import json
import os

import pytest

from train import main as cli
from train import paper, policy
from train.policy import variant_name
from train.paper_tables import EX3_KEEP_STATE, Model


def _finetune_cfg(argv, variant="Ex3"):
    args = cli.parse_args(argv)  # the default stage: nothing on disk is asked for
    return cli.finetune_config(args, policy.make_config("sim_small", "Ex0"), variant)


@pytest.mark.parametrize("argv, keep", [
    ([], True),                                                   # the recipe
    (["--contact-query", "tactile"], False),                      # the paper's switch
    (["--contact-query", "tactile", "--set", "keep_state_in_contact=true"], True),  # --set comes last
    (["--set", "keep_state_in_contact=false"], False),
])
def test_the_contact_query_flag_sets_the_fine_tune_config(argv, keep):
    cfg = _finetune_cfg(argv)
    assert cfg.keep_state_in_contact is keep
    assert variant_name(cfg) == ("Ex3+state" if keep else "Ex3")


def test_ungated_variants_are_named_as_they_are():
    assert variant_name(_finetune_cfg([], "Ex0")) == "Ex0"
    assert variant_name(_finetune_cfg([], "Ex4")) == "Ex4"  # direct incorporation: no query switch to keep out


def test_bad_contact_query_is_refused(capsys):
    with pytest.raises(SystemExit):
        cli.parse_args(["--contact-query", "state"])
    assert "--contact-query" in capsys.readouterr().err


def test_train_paper_trains_the_paper_rows_with_the_switch(tmp_path):
    run = str(tmp_path / "run")
    os.makedirs(run)
    runner = paper.Runner(paper.parse_args(["table3", "--run", run, "--finetune-steps", "5", "--pretrained", cli.SHIPPED]))
    calls = []
    runner._main = lambda argv, seconds_left: calls.append(argv)
    runner.demo_tasks = lambda: ["stamp"]
    for model in (Model("finetune", "Ex3"), EX3_KEEP_STATE):
        runner._train(paper.Job("train", model, 0), None)
    os.makedirs(runner.demos, exist_ok=True)  # what parse_args checks of the demo folder: its manifest's tasks
    with open(os.path.join(runner.demos, "manifest.json"), "w") as f:
        json.dump({"tasks": ["stamp"], "shards": []}, f)
    for argv, keep in zip(calls, (False, True)):
        args = cli.parse_args(argv)
        cfg = cli.finetune_config(args, policy.make_config("sim_small", "Ex0"), args.variant[0])
        assert cfg.keep_state_in_contact is keep, argv
