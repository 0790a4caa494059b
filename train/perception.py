"""The perception rung: can the slow stream locate the object on scenes it has not seen?

Behaviour cloning asks the slow stream to turn pixels into "where is the object, where does it go" through
the action loss alone. This rung asks it directly: the slow stream and the privileged probe
(`atvla_jax/privileged_probe.py`), and nothing else, are trained to read the simulator's target pose
(`obs["privileged"]`, normalized) off one demo frame's images and instruction, and the error is measured
in millimetres on frames of the training demos and of held-out demos (another generation seed) as
training goes. A vision path that reaches a few mm on held-out scenes gives the action expert what it
needs; one that is good only on its training scenes memorizes them, and behaviour cloning on top of it
cannot generalize either. Compare vision paths (`--set vision_stem=conv`, `image_norm`, sizes) here in
minutes before paying for a policy run.

    python -m train.perception [--demos TRAIN_DIR] [--scenes SCENES_DIR] --heldout HELDOUT_DIR [--tasks pick_place]
        [--steps 2000] [--batch 64] [--set FIELD=VALUE ...] [--json PATH]

Training frames: every valid frame of the demos and/or the reset scenes of `envs_mjx.scenes`. Prints and
returns rows {step, loss, <set>_object_mm, <set>_goal_mm} for set = train (a fixed sample of the training
frames), heldout (all frames of the held-out demos) and heldout_start (their first frames, the layouts);
object = xyz of the reached object, goal = xy of where it goes (one-arm layout, docs/interfaces.md).
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from train import policy
from train.grounding import sample_frames
from train.image_sensitivity import probe_errors_mm
from train.optimizer import AdamWConfig, adamw

SUBTREES = ("slow", "privileged_probe")


def demo_frames(ds) -> dict:
    """The valid frames of a privileged DemoDataset, flat: images uint8 [M, 3, H, W, 3], instruction, privileged."""
    valid = np.arange(ds.horizon)[None, :] < ds.length[:, None]
    ep = np.nonzero(valid)[0]
    return {"images": ds.data["images"][valid], "instruction": ds.data["instruction"][ep],
            "privileged": ds.data["privileged"][valid]}


def frame_batch(frames: dict, rng: np.random.Generator, n: int, mean, std) -> dict:
    """`n` random frames of a flat frame dict (`train.grounding.sample_frames`), the images in [0, 1]."""
    b = sample_frames(frames, rng, n, mean, std)
    return {**b, "slow": {**b["slow"], "images": b["slow"]["images"].astype(np.float32) / 255.0}}


def run(cfg, train_frames: dict, heldout: dict, *, steps: int, batch: int, lr: float = 1e-3, seed: int = 0,
        eval_every: int = 250, eval_frames: int = 256, progress: bool = True, on_row=None) -> list[dict]:
    """Train the slow stream + probe on `train_frames` (flat frame dicts); rows of the errors on a fixed sample
    of the training frames and of each held-out frame dict of `heldout` {name: frames} every `eval_every`.
    `on_row(rows)` is called after every row (e.g. to write them, so a run cut off by a time limit keeps them)."""
    from train.normalization import STD_FLOOR
    priv = train_frames["privileged"]
    mean, std = priv.mean(0).astype(np.float32), np.maximum(priv.std(0), STD_FLOOR).astype(np.float32)
    full = policy.init_params(jax.random.PRNGKey(seed), cfg)
    params = {k: full[k] for k in SUBTREES}
    opt = adamw(AdamWConfig(lr=lr, warmup_steps=min(100, steps // 10), total_steps=steps))
    opt_state = opt.init(params)

    @jax.jit
    def step_fn(params, opt_state, step, b):
        def probe_loss(p):
            tokens, mask = policy.model.slow_tokens(p["slow"], b["slow"], cfg)
            return policy.model.probe_loss(policy.model.privileged_probe(p["privileged_probe"], tokens, mask),
                                           b["target"])
        loss, grads = jax.value_and_grad(probe_loss)(params)
        params, opt_state, _ = opt.update(step, grads, opt_state, params)
        return params, opt_state, loss

    measure = jax.jit(lambda p, b: probe_errors_mm(p, b["slow"], b["target"], cfg, std))
    fixed = {name: frame_batch(f, np.random.default_rng(12345), eval_frames, mean, std)
             for name, f in {"train": train_frames, **heldout}.items()}
    rows, t0, loss = [], time.perf_counter(), float("nan")
    for s in range(steps + 1):
        if s % eval_every == 0 or s == steps:
            row = {"step": s, "loss": float(loss), "wall_s": round(time.perf_counter() - t0, 1)}
            for name, b in fixed.items():
                row.update({f"{name}_{k}": round(float(v), 2) for k, v in measure(params, b).items()})
            rows.append(row)
            if on_row is not None:
                on_row(rows)
            if progress:
                print(json.dumps(row), flush=True)
        if s == steps:
            break
        b = frame_batch(train_frames, np.random.default_rng([seed, s]), batch, mean, std)
        params, opt_state, loss = step_fn(params, opt_state, s, b)
    return rows


def _manifest(root: str) -> dict:
    with open(f"{root}/manifest.json") as f:
        return json.load(f)


def main(argv=None) -> int:
    from train.dataset import DemoDataset
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--demos", default=None, help="training demo folder")
    p.add_argument("--scenes", default=None, help="training scenes folder (python -m envs_mjx.scenes)")
    p.add_argument("--heldout", required=True, help="held-out demo folder (other seed, same image size) or scenes folder")
    p.add_argument("--tasks", nargs="+", default=None, help="tasks of both folders to use (default: the held-out's)")
    p.add_argument("--config", default="sim_small")
    p.add_argument("--set", nargs="+", default=[], metavar="FIELD=VALUE", help="model config overrides")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-every", type=int, default=250)
    p.add_argument("--episodes", type=int, default=None, help="training episodes per task (default: all)")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    for name, v in (("--steps", a.steps), ("--batch", a.batch), ("--eval-every", a.eval_every)):
        if v < 1:
            p.error(f"{name} {v}: expected >= 1")
    try:
        cfg = policy.with_overrides(policy.make_config(a.config, "Ex0", image_norm="standard", aux_privileged=1.0),
                                    a.set)
    except (TypeError, ValueError) as e:
        p.error(f"--set: {e}")
    from envs_mjx.scenes import is_scenes, load_scenes
    if is_scenes(a.heldout):  # held-out layouts only (reset frames)
        tasks = a.tasks or _manifest(a.heldout)["tasks"]
        heldout_sets = {"heldout_start": load_scenes(a.heldout, tasks)}
        n_held = heldout_sets["heldout_start"]["privileged"].shape[0]
    else:
        heldout = DemoDataset(a.heldout, tasks=a.tasks, tactile_format=None, privileged=True)
        tasks = a.tasks or heldout.tasks
        held = demo_frames(heldout)
        first = np.concatenate([[0], np.cumsum(heldout.length)[:-1]])  # each held-out episode's first frame
        heldout_sets = {"heldout": held, "heldout_start": {k: v[first] for k, v in held.items()}}
        n_held = heldout.num_episodes
    sources = []
    if a.demos:
        sources.append(demo_frames(DemoDataset(a.demos, tasks=tasks, tactile_format=None, privileged=True,
                                               episodes=a.episodes)))
    if a.scenes:
        sources.append(load_scenes(a.scenes, tasks))
    if not sources:
        p.error("give --demos and/or --scenes (the training frames)")
    train_frames = {k: np.concatenate([s[k] for s in sources]) for k in ("images", "instruction", "privileged")}
    print(f"[perception] {cfg.name} stem={cfg.vision_stem} norm={cfg.image_norm} image={cfg.image_size}: "
          f"{train_frames['privileged'].shape[0]} training frames ({'demos' if a.demos else ''}"
          f"{' + ' if a.demos and a.scenes else ''}{'scenes' if a.scenes else ''}) / {n_held} held-out "
          f"{'scenes' if is_scenes(a.heldout) else 'episodes'} of {tasks}", flush=True)
    def write(rows):  # after every row: a run stopped by a time limit keeps what it measured
        if a.json:
            with open(a.json, "w") as f:
                json.dump({"config": cfg.name, "set": a.set, "demos": a.demos, "scenes": a.scenes,
                           "heldout": a.heldout, "tasks": tasks, "frames": int(train_frames["privileged"].shape[0]),
                           "steps": a.steps, "batch": a.batch, "lr": a.lr, "finished": rows[-1]["step"] == a.steps,
                           "rows": rows}, f, indent=1)

    run(cfg, train_frames, heldout_sets, steps=a.steps, batch=a.batch, lr=a.lr, seed=a.seed,
        eval_every=a.eval_every, on_row=write)
    return 0


if __name__ == "__main__":
    sys.exit(main())
