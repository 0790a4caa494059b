"""Training configs: frozen dataclasses per stage, with presets per model config name.

Model configs live in atvla_jax.config; a run pairs one with a TrainConfig per stage.
"""
from __future__ import annotations

import dataclasses
import math

from train.augment import make_augment
from train.optimizer import AdamWConfig


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainConfig:
    steps: int = 300
    batch_size: int = 32      # global batch; split over the devices of the mesh
    lr: float = 3e-4
    warmup_steps: int = 30
    min_lr_ratio: float = 0.1
    weight_decay: float = 1e-4
    clip_norm: float = 1.0
    b2: float = 0.95
    seed: int = 0
    log_every: int = 10
    ckpt_every: int = 0       # 0: checkpoint only at the end of the stage
    freeze_slow: bool = False  # keep params["slow"] (the VLM stand-in) fixed; no backward through it
    # Remedies for the copycat shortcut (train/ema.py, train/augment.py); 0 = off, the behaviour of runs
    # from before they existed (a checkpoint whose train config lacks a field resumes as if it were 0).
    ema_decay: float = 0.0     # EMA of the weights, decay warmed up as min(d, (1+s)/(10+s)); eval/fine-tune use it
    aug_shift: int = 0         # random shift of each camera image by up to this many pixels (edge padding)
    state_noise: float = 0.0   # std of Gaussian noise on the normalized state
    state_dropout: float = 0.0  # probability per sample of zeroing the whole normalized state
    grounding_batch: int = 0   # rendered scenes per step for the probe's co-training (train/grounding.py); 0 = off

    def __post_init__(self):
        checks = {"ema_decay": 0.0 <= self.ema_decay < 1.0, "aug_shift": self.aug_shift >= 0,
                  "state_noise": self.state_noise >= 0.0, "state_dropout": 0.0 <= self.state_dropout < 1.0}
        bad = [f"{k}={getattr(self, k)!r}" for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"TrainConfig: {', '.join(bad)} out of range (ema_decay and state_dropout in [0, 1), "
                             "aug_shift and state_noise >= 0)")
        # a stage of 0 steps or a batch of 0 would train nothing, silently
        for name, low in {"steps": 1, "batch_size": 1, "warmup_steps": 0, "log_every": 1, "ckpt_every": 0,
                          "seed": 0}.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"TrainConfig: {name}={value!r}: expected an integer >= {low}")
        for name, (ok, allowed) in {"lr": (lambda x: x > 0, "> 0"), "min_lr_ratio": (lambda x: 0 <= x <= 1, "in [0, 1]"),
                                    "weight_decay": (lambda x: x >= 0, ">= 0"), "b2": (lambda x: 0 < x < 1, "in (0, 1)"),
                                    "clip_norm": (lambda x: True, "(<= 0: off)")}.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or not ok(value):
                raise ValueError(f"TrainConfig: {name}={value!r}: expected a finite number {allowed}")

    def adamw(self) -> AdamWConfig:
        return AdamWConfig(lr=self.lr, warmup_steps=self.warmup_steps, total_steps=self.steps,
                           min_lr_ratio=self.min_lr_ratio, b2=self.b2, weight_decay=self.weight_decay,
                           clip_norm=self.clip_norm)

    def augment(self):
        """The on-device batch augmentation of this config (train/augment.py), or None when all are off."""
        return make_augment(shift=self.aug_shift, noise=self.state_noise, dropout=self.state_dropout)


# Stage presets per model config. sim_small fits the 20-minute CPU budget of `python -m train.main`;
# sim is the one-GPU setting.
PRESETS = {
    "sim_small": {
        "pretrain": TrainConfig(steps=150, batch_size=16, lr=1e-3, warmup_steps=15, ckpt_every=50),
        # lr 1e-4, not 5e-4: at 5e-4 the default run's 100 steps cost the shipped checkpoint 10-35 points of grasp
        # (docs/results.md, "The default run"); the pretraining ended at 3e-5
        "finetune": TrainConfig(steps=100, batch_size=16, lr=1e-4, warmup_steps=10, ckpt_every=50, freeze_slow=True),
    },
    "sim": {
        "pretrain": TrainConfig(steps=3000, batch_size=128, lr=3e-4, warmup_steps=200, log_every=50, ckpt_every=1000),
        "finetune": TrainConfig(steps=1500, batch_size=128, lr=2e-4, warmup_steps=100, log_every=50, ckpt_every=500,
                                freeze_slow=True),
    },
}


# The pretraining recipe (docs/results.md, "Policies that learn"): what `python -m train.main` pretrains with
# unless `--plain` (the settings of the runs before it). Model-config fields, train-config fields, and pose targets
# relative to the state.
RECIPE_MODEL = {"aux_privileged": 1.0, "cross_gate_open": True, "image_norm": "standard"}
RECIPE_TRAIN = {"ema_decay": 0.999}
RECIPE_RELATIVE_ACTIONS = True


def preset(model_name: str, stage: str, **overrides) -> TrainConfig:
    table = PRESETS.get(model_name, PRESETS["sim"])
    return dataclasses.replace(table[stage], **overrides)
