"""One training stage end to end: state init (fresh, from pretrained, or resumed), the loop, checkpoints.

Run-folder layout of a stage `OUT/`:
  config.json      model config, train config, tasks, dataset
  metrics.jsonl    one line per logged step (loss, action_loss, gate_*, lr, grad_norm, wall_s, samples_per_s), and
                   at every checkpoint the image-swap test (`swap_image_mm`, `swap_noise_mm`, ...:
                   train/image_sensitivity.py) on a fixed batch of demo frames
  ckpt/step_N/     arrays.npz + meta.json (checkpoint.py); meta.extra holds model_config, train_config,
                   compute (how the run computed: a record, not checked on resume), norm_stats, tokenizer, tasks.
                   With `ema_decay` > 0 the npz also holds `ema/...`, the weight average (train/ema.py),
                   which `load_policy` returns by default.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import os

import jax
import numpy as np

from train import checkpoint, policy, sharding
from train.config import TrainConfig
from train.dataset import DemoDataset, prefetch
from train.image_sensitivity import image_sensitivity, probe_batch
from train.loop import NonFiniteLoss, run_loop
from train.metrics import JsonlWriter
from train.normalization import NormStats
from train.optimizer import adamw
from train.train_state import TrainState
from train.train_step import make_train_step


WEIGHTS = ("auto", "ema", "params")


SWAP_FRAMES = 64  # demo frames of the image-swap test logged at every checkpoint (`swap_*` rows of metrics.jsonl)


@dataclasses.dataclass(frozen=True)
class LoadedPolicy:
    params: dict
    cfg: policy.Config
    stats: NormStats
    meta: dict
    weights: str = "params"  # which leaves `params` holds: "ema" (the weight average) or "params" (the raw ones)
    compute: policy.Compute = policy.COMPUTE  # how the checkpoint's run computed (`policy.compute_of_checkpoint`)


def _math_fields(train_config: dict) -> dict:
    """The train config without what cannot change the result (logging and checkpoint cadence)."""
    return {k: v for k, v in train_config.items() if k not in ("log_every", "ckpt_every")}


def _with_defaults(train_config: dict) -> dict:
    """A checkpoint's train config with the fields added since it was written at their defaults (which
    are the old behaviour: every option added to TrainConfig is off by default)."""
    return {**dataclasses.asdict(TrainConfig()), **train_config}


def has_ema(meta: dict) -> bool:
    """Whether the checkpoint of `meta` holds a weight EMA (`ema/...` leaves)."""
    return any(k.startswith("ema/") for k in meta.get("leaves", {}))


def load_policy(path: str, weights: str = "auto") -> LoadedPolicy:
    """Params, model config and normalization stats of a checkpoint folder (or of a stage's latest).

    `weights`: "auto" = the weight EMA when the checkpoint has one, else the raw params; "ema" (an error
    without one); "params" = the raw params. `LoadedPolicy.weights` says which came back.
    """
    if weights not in WEIGHTS:
        raise ValueError(f"weights={weights!r}: expected one of {WEIGHTS}")
    found = checkpoint.resolve(path)
    if found is None:
        raise checkpoint.CheckpointError(f"no checkpoint under {path}")
    path = found
    meta = checkpoint.read_meta(path)
    cfg = policy.config_from_json(meta["extra"]["model_config"])
    template = jax.eval_shape(lambda: policy.init_params(jax.random.PRNGKey(0), cfg))
    if weights == "auto":
        weights = "ema" if has_ema(meta) else "params"
    elif weights == "ema" and not has_ema(meta):
        raise checkpoint.CheckpointError(f"checkpoint {path} has no weight EMA (trained with ema_decay 0)")
    params, meta = checkpoint.restore(path, template, prefix=weights)
    return LoadedPolicy(params=params, cfg=cfg, stats=NormStats.from_json(meta["extra"]["norm_stats"]), meta=meta,
                        weights=weights, compute=policy.compute_of_checkpoint(meta["extra"]))


def train_stage(out: str, cfg: policy.Config, tcfg: TrainConfig, dataset: DemoDataset, mesh, *,
                init_from: LoadedPolicy | None = None, until: int | None = None, progress: bool = True,
                desc: str = "train", max_seconds: float | None = None, grounding=None,
                compute: policy.Compute = policy.COMPUTE, loss_fn=None, train_only: tuple[str, ...] = (),
                extra_meta: dict | None = None) -> tuple[TrainState, NormStats]:
    """Train `cfg` on `dataset` for `tcfg.steps` (resuming from `out/ckpt` when present).

    `init_from`: pretrained weights copied into every matching leaf (new tactile/gate leaves fresh) and
    its normalization stats reused (else the dataset's); `load_policy` gives the init checkpoint's EMA when it
    has one. `compute`: how the loss is computed (`config.Compute`); a run resumes with any other.
    `grounding`: a `train.grounding.GroundingSource` whose scenes join every batch (`tcfg.grounding_batch` of
    them) for the privileged probe's co-training. `until` stops early after that step (the schedule stays
    tcfg.steps); so does `max_seconds` of training wall time (then the checkpoint is saved and a later call with the same arguments resumes). A non-finite loss stops
    training with `NonFiniteLoss` naming the step and the batch's episodes (nothing of that state is saved).
    `loss_fn(params, batch, key) -> (loss, metrics)` replaces the model's loss (e.g. `train.distill`'s);
    `train_only`: param-path prefixes, the only leaves trained (empty: all but the frozen ones); `extra_meta`: more
    fields for the checkpoint's meta.extra.
    """
    sharding.check_batch_size(tcfg.batch_size, mesh)
    os.makedirs(out, exist_ok=True)
    stats = init_from.stats if init_from is not None else dataset.stats
    key = jax.random.PRNGKey(tcfg.seed)
    k_init, k_state = jax.random.split(key)
    if init_from is not None:
        params, report = policy.init_from_pretrained(k_init, cfg, init_from.params)
    else:
        params, report = policy.init_params(k_init, cfg), None
    trainable = policy.trainable_mask(params, tcfg.freeze_slow, train_only)
    optimizer = adamw(tcfg.adamw(), trainable)
    state = TrainState.create(params, optimizer, k_state, ema=tcfg.ema_decay > 0)
    extra = {"model_config": policy.config_to_json(cfg), "train_config": dataclasses.asdict(tcfg),
             "compute": policy.compute_to_json(compute), "norm_stats": stats.to_json(),
             "tokenizer": dataset.manifest.get("tokenizer", {}), "tasks": dataset.tasks,
             "stage_names": dataset.manifest.get("stage_names", {}), **(extra_meta or {})}
    if init_from is not None:  # provenance of a warm start or fine-tune: which checkpoint, which of its weights
        extra["init_from"] = {"step": init_from.meta.get("step"), "sha256": init_from.meta.get("sha256"),
                              "weights": init_from.weights}
    ckpt_dir = os.path.join(out, "ckpt")
    last = checkpoint.latest(ckpt_dir)
    if last is not None:
        meta = checkpoint.read_meta(last)
        # the model must match (fields added since: defaults; compute options are no part of it)
        checkpoint.check_extra(meta, "model_config", extra["model_config"], last,
                               got=policy.config_to_json(policy.config_from_json(meta["extra"]["model_config"])))
        checkpoint.check_extra(meta, "train_config", _math_fields(extra["train_config"]), last,
                               got=_math_fields(_with_defaults(meta["extra"].get("train_config", {}))))
        state, _ = checkpoint.restore(last, state)
        resumed = NormStats.from_json(meta["extra"]["norm_stats"])
        if resumed.relative_actions != stats.relative_actions:
            raise ValueError(f"{last} was trained on {'relative' if resumed.relative_actions else 'absolute'} actions; "
                             f"this run asks for {'relative' if stats.relative_actions else 'absolute'} ones "
                             "(use another run folder, or the same action space)")
        if resumed.per_step != stats.per_step:
            raise ValueError(f"{last} normalizes its actions per {'chunk step' if resumed.per_step else 'dimension'}; "
                             f"this run asks for per {'chunk step' if stats.per_step else 'dimension'} "
                             "(use another run folder, or the same --action-norm)")
        stats = resumed
    with open(os.path.join(out, "config.json"), "w") as f:
        json.dump({**extra, "dataset": dataset.root, "devices": mesh.size,
                   "init": None if report is None else {k: len(v) for k, v in report.items()},
                   "init_weights": None if init_from is None else init_from.weights,
                   "fresh_leaves": None if report is None else report["fresh"]}, f, indent=1)

    start = int(state.step)
    stop = min(tcfg.steps, until if until is not None else tcfg.steps)
    state = sharding.put_replicated(state, mesh)
    if start >= stop:
        return state, stats
    step_fn = make_train_step(loss_fn or functools.partial(policy.loss, cfg=cfg, compute=compute), optimizer, mesh, trainable,
                              augment=tcfg.augment(), ema_decay=tcfg.ema_decay)
    if tcfg.grounding_batch and (grounding is None or not cfg.aux_privileged):
        raise ValueError(f"grounding_batch={tcfg.grounding_batch} needs a scenes source and a model with the "
                         "privileged probe (aux_privileged > 0)")

    def make_batch(step):
        rng = np.random.default_rng([tcfg.seed, step])
        batch = dataset.sample(rng, tcfg.batch_size, cfg.chunk, cfg.dual_stream, stats)
        if tcfg.grounding_batch:
            batch["grounding"] = grounding.sample(rng, tcfg.grounding_batch, stats)
        return batch
    batches = prefetch(make_batch, range(start, stop), lambda b: sharding.put_batch(b, mesh))
    probe = probe_batch(dataset, SWAP_FRAMES, cfg, stats)
    with JsonlWriter(os.path.join(out, "metrics.jsonl")) as writer:
        def save(st):
            checkpoint.save(ckpt_dir, int(st.step), st, extra)
            # the image-swap test beside the loss, at every checkpoint
            swap = image_sensitivity(st.ema if st.ema is not None else st.params, probe, jax.random.PRNGKey(0),
                                     cfg, stats)
            writer.write(int(st.step) - 1, {f"swap_{k}": v for k, v in swap.items()})
            if progress:
                print(f"[{desc}] step {int(st.step)}: actions move {swap['image_mm']:.1f} mm when the images are "
                      f"swapped ({swap['noise_mm']:.1f} mm for new noise, demo chunks differ by "
                      f"{swap['target_mm']:.1f} mm)", flush=True)

        try:
            state = run_loop(state, step_fn, batches, start=start, total_steps=stop, writer=writer,
                             log_every=tcfg.log_every, ckpt_every=tcfg.ckpt_every, save=save,
                             samples_per_step=tcfg.batch_size, desc=desc, progress=progress, max_seconds=max_seconds)
        except NonFiniteLoss as e:
            episodes = sorted(set(make_batch(e.step)["episode"].tolist()))
            e.add_note(f"the batch of step {e.step} drew episodes {episodes[:32]} of {dataset.root} (the first "
                       f"non-finite one is at most {tcfg.log_every} steps earlier)")
            raise
        save(state)
    return state, stats
