"""Training and closed-loop evaluation of AT-VLA: datasets, optimizer, train loop, checkpoints, eval, CLI.

`python -m train.main --help` lists the stages (demos -> pretrain -> fine-tune -> evaluate).
"""
