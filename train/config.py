"""Training configs: frozen dataclasses per stage, with presets per model config name.

Model configs live in atvla_jax.config; a run pairs one with a TrainConfig per stage.
"""
from __future__ import annotations

import dataclasses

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

    def adamw(self) -> AdamWConfig:
        return AdamWConfig(lr=self.lr, warmup_steps=self.warmup_steps, total_steps=self.steps,
                           min_lr_ratio=self.min_lr_ratio, b2=self.b2, weight_decay=self.weight_decay,
                           clip_norm=self.clip_norm)


# Stage presets per model config. sim_small fits the 20-minute CPU budget of `python -m train.main`;
# sim is the one-GPU setting.
PRESETS = {
    "sim_small": {
        "pretrain": TrainConfig(steps=150, batch_size=16, lr=1e-3, warmup_steps=15, ckpt_every=50),
        "finetune": TrainConfig(steps=100, batch_size=16, lr=5e-4, warmup_steps=10, ckpt_every=50, freeze_slow=True),
    },
    "sim": {
        "pretrain": TrainConfig(steps=3000, batch_size=128, lr=3e-4, warmup_steps=200, log_every=50, ckpt_every=1000),
        "finetune": TrainConfig(steps=1500, batch_size=128, lr=2e-4, warmup_steps=100, log_every=50, ckpt_every=500,
                                freeze_slow=True),
    },
}


def preset(model_name: str, stage: str, **overrides) -> TrainConfig:
    table = PRESETS.get(model_name, PRESETS["sim"])
    return dataclasses.replace(table[stage], **overrides)
