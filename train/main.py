"""`python -m train.main`: demos -> pretrain -> fine-tune -> closed-loop eval, or one stage of it.

    python -m train.main                       # fine-tune Ex3 from the shipped checkpoint + eval (CPU; <= 20 min)
    python -m train.main --from-scratch        # the whole story at sim_small scale: demos, pretrain (the recipe), ...
    python -m train.main demos    --run R      # scripted demos of the tasks (envs_mjx.generate)
    python -m train.main pretrain --run R      # vanilla VLA (Ex0, no touch) on all demo tasks (the recipe; --plain: not)
    python -m train.main finetune --run R --variant Ex3 --format force6d
    python -m train.main eval     --run R --models finetune_Ex3 pretrain --eval-tasks stamp pick_place

Run folder R: demos/, pretrain/, finetune_<variant>/, eval/ (eval.json, eval.md), timings.json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

ALL_TASKS = ("stamp", "wipe_vase", "unscrew_lid", "unzip_bag", "pick_place", "open_drawer")
STAGES = ("all", "demos", "pretrain", "finetune", "eval")
# the pretrained vanilla VLA the repo ships (checkpoints/README.md), found from the repo root whatever the cwd
SHIPPED_NAME = "checkpoints/vanilla_sim_small"
SHIPPED = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), SHIPPED_NAME)

# Defaults of the no-argument run, sized for 2 shared CPU cores in <= 20 minutes.
DEFAULTS = {"config": "sim_small", "run": "runs/default", "demo_episodes": 8, "eval_tasks": ["stamp", "pick_place"],
            "episodes": 8, "eval_batch": 8}


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m train.main", formatter_class=argparse.RawDescriptionHelpFormatter,
        description=__doc__.split("\n\n", 1)[1] if "\n\n" in __doc__ else __doc__)
    p.add_argument("stage", nargs="?", default="all", choices=STAGES,
                   help="which stage to run (default: all of them, in order; finished stages are reused)")
    g = p.add_argument_group("run")
    g.add_argument("--run", default=DEFAULTS["run"], help="run folder (default: %(default)s)")
    g.add_argument("--config", default=DEFAULTS["config"], help="model config: sim_small | sim | go1 (default: %(default)s)")
    g.add_argument("--devices", type=int, default=0, help="devices in the data-parallel mesh (0 = all local devices)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--set", nargs="+", default=[], metavar="FIELD=VALUE",
                   help="override model config fields, e.g. --set expert_layers=2 chunk=8")
    g.add_argument("--compile-cache", default=os.environ.get("JAX_COMPILATION_CACHE_DIR", ".jax_cache"),
                   help="persistent XLA compilation cache folder ('' = off; default: %(default)s)")
    g.add_argument("--no-progress", action="store_true", help="no progress bars")
    g = p.add_argument_group("demos")
    g.add_argument("--tasks", nargs="+", default=None,
                   help="tasks of the demos and of training (default: all six; the default run from the shipped "
                        "checkpoint: the --eval-tasks)")
    g.add_argument("--demo-episodes", type=int, default=DEFAULTS["demo_episodes"], help="scripted episodes per task")
    g.add_argument("--demos", default=None, help="use this demo folder instead of RUN/demos")
    g = p.add_argument_group("training")
    g.add_argument("--pretrain-steps", type=int, default=None, help="default: the config's preset")
    g.add_argument("--finetune-steps", type=int, default=None, help="default: the config's preset")
    g.add_argument("--steps", type=int, default=None, help="steps of the single stage run (pretrain or finetune)")
    g.add_argument("--batch", type=int, default=None, help="global batch size (default: the preset)")
    g.add_argument("--lr", type=float, default=None)
    g.add_argument("--variant", nargs="+", default=["Ex3"],
                   help="fine-tune variant(s) of the paper's Table 3: Ex0 (vanilla) .. Ex7 (default: Ex3)")
    g.add_argument("--format", default=None, choices=["force6d", "marker2d", "vt_image"],
                   help="tactile format; picks the variant with the same components and this format (Ex3 -> Ex5/Ex7)")
    g.add_argument("--finetune-tasks", nargs="+", default=None, help="fine-tune on these tasks (default: --tasks)")
    g.add_argument("--train-slow", action="store_true", help="fine-tune the slow stream too (default: frozen)")
    g.add_argument("--init", default=None, help="pretrained checkpoint or stage folder (default: RUN/pretrain; the "
                   f"`all` run: the shipped {SHIPPED_NAME} unless --from-scratch)")
    g.add_argument("--from-scratch", action="store_true",
                   help="`all`: the whole story from demos on (pretrain here) instead of fine-tuning the shipped checkpoint")
    g.add_argument("--relative-actions", action="store_true",
                   help="pretrain on pose targets relative to the current state (train.action_space); "
                        "fine-tuning inherits the choice from its init checkpoint")
    g.add_argument("--plain", action="store_true",
                   help="pretrain without the recipe (train/config.py RECIPE_*: privileged probe, open cross-attention "
                        "gate, standardized pixels, weight EMA, relative actions): the settings of the earlier runs")
    g.add_argument("--max-minutes", type=float, default=None, metavar="M",
                   help="stop each training stage after M minutes of steps, save its checkpoint and go on (the "
                        "schedule keeps --steps; the same command resumes). For a lent machine's lease")
    g.add_argument("--ckpt-every", type=int, default=None, metavar="N",
                   help="checkpoint (and log the image-swap test) every N steps (default: the preset)")
    g.add_argument("--ema", type=float, default=None, metavar="DECAY",
                   help="keep an EMA of the weights with this decay (e.g. 0.999; warmed up as min(d, (1+s)/(10+s))); "
                        "eval and fine-tuning then use the average (default: the preset, off)")
    g.add_argument("--aug-shift", type=int, default=None, metavar="PIXELS",
                   help="random shift of each camera image by up to this many pixels, edge-padded (default: off)")
    g.add_argument("--state-noise", type=float, default=None, metavar="STD",
                   help="std of Gaussian noise added to the normalized state in training (default: off)")
    g.add_argument("--state-dropout", type=float, default=None, metavar="P",
                   help="probability per sample of zeroing the whole normalized state in training (default: off)")
    g = p.add_argument_group("evaluation")
    g.add_argument("--models", nargs="+", default=None,
                   help="stage folders under RUN (or paths) to evaluate (default: the fine-tuned variants; add `pretrain` "
                        "for the vanilla pretrained model, at one more compile per task)")
    g.add_argument("--eval-tasks", nargs="+", default=DEFAULTS["eval_tasks"], help="tasks evaluated closed loop")
    g.add_argument("--episodes", type=int, default=DEFAULTS["episodes"], help="closed-loop episodes per task and touch mode")
    g.add_argument("--eval-batch", type=int, default=DEFAULTS["eval_batch"], help="episodes per jitted rollout (vmap width)")
    g.add_argument("--horizon", type=int, default=0, help="control steps per episode (0 = the task's horizon)")
    g.add_argument("--exec-steps", type=int, default=4,
                   help="actions executed from each fresh chunk (default 4, as the recipe was measured; 1 = re-plan every step)")
    g.add_argument("--touch", nargs="+", default=None, choices=["with", "zeros", "dropout"],
                   help="touch conditions at inference (default: all three)")
    g.add_argument("--eval-seed", type=int, default=None, metavar="S",
                   help="seed of the closed-loop episodes (reset and policy keys; default: 1000 + --seed)")
    g.add_argument("--on-demos", type=int, default=None, metavar="SEED",
                   help="reset episode i from demo i's key of `envs_mjx.generate --seed SEED` (the training scenes: "
                        "the memorize rung; policy keys still come from --eval-seed)")
    return p.parse_args(argv)


class Timer:
    """Wall time per stage, written to RUN/timings.json."""

    def __init__(self, run: str):
        self.path = os.path.join(run, "timings.json")
        self.times = json.load(open(self.path)) if os.path.exists(self.path) else {}

    def record(self, name: str, seconds: float) -> None:
        self.times[name] = round(seconds, 1)
        os.makedirs(os.path.dirname(self.path), exist_ok=True)
        with open(self.path, "w") as f:
            json.dump(self.times, f, indent=1)


def demos_dir(args) -> str:
    return args.demos or os.path.join(args.run, "demos")


def stage_demos(args) -> str:
    out = demos_dir(args)
    if os.path.exists(os.path.join(out, "manifest.json")):
        print(f"[demos] reusing {out}")
        return out
    from train.demos import generate
    return generate(out, tasks=args.tasks, episodes=args.demo_episodes, seed=args.seed, image_size=_image_size(args),
                    progress=not args.no_progress)


def model_config(args, variant: str, tactile_format=None):
    """The named model config with the recipe's fields (unless --plain) and the --set overrides."""
    from train import policy
    from train.config import RECIPE_MODEL
    recipe = {} if args.plain else RECIPE_MODEL
    return with_set(args, lambda: policy.make_config(args.config, variant, tactile_format, **recipe))


def with_set(args, build):
    """The config `build()` makes, with the --set overrides (a bad field or value exits naming it)."""
    from train import policy
    try:
        return policy.with_overrides(build(), args.set)
    except ValueError as e:
        raise SystemExit(f"--set: {e}") from e


def _image_size(args) -> int:
    return model_config(args, "Ex0").image_size


def _mesh(args):
    from train import sharding
    return sharding.make_mesh(args.devices)


def _tcfg(args, stage: str, steps: int | None):
    from train.config import RECIPE_TRAIN, preset
    over = {k: v for k, v in (("steps", steps), ("batch_size", args.batch), ("lr", args.lr), ("seed", args.seed),
                              ("ema_decay", args.ema), ("aug_shift", args.aug_shift), ("state_noise", args.state_noise),
                              ("state_dropout", args.state_dropout), ("ckpt_every", args.ckpt_every)) if v is not None}
    if stage == "pretrain" and not args.plain and args.ema is None:
        over.update(RECIPE_TRAIN)
    if stage == "finetune" and args.train_slow:
        over["freeze_slow"] = False
    try:
        return preset(args.config, stage, **over)
    except ValueError as e:  # an out-of-range --ema / --state-dropout / ...
        raise SystemExit(str(e)) from e


def relative_actions(args) -> bool:
    """Pose targets relative to the state: --relative-actions, or the recipe's choice unless --plain."""
    from train.config import RECIPE_RELATIVE_ACTIONS
    return args.relative_actions or (not args.plain and RECIPE_RELATIVE_ACTIONS)


def stage_pretrain(args, mesh) -> str:
    from train.dataset import DemoDataset
    from train.trainer import train_stage
    cfg = model_config(args, "Ex0")
    dataset = DemoDataset(demos_dir(args), tasks=args.tasks, tactile_format=None,
                          relative_chunk=cfg.chunk if relative_actions(args) else 0,
                          privileged=cfg.reads_privileged)
    out = os.path.join(args.run, "pretrain")
    tcfg = _tcfg(args, "pretrain", args.steps if args.stage == "pretrain" else args.pretrain_steps)
    print(f"[pretrain] {cfg.name} Ex0{'' if args.plain else ' (recipe)'}, "
          f"{'relative' if relative_actions(args) else 'absolute'} actions, on "
          f"{len(dataset.tasks)} tasks ({dataset.num_episodes} episodes), "
          f"{tcfg.steps} steps x {tcfg.batch_size} on {mesh.size} device(s) -> {out}")
    train_stage(out, cfg, tcfg, dataset, mesh, progress=not args.no_progress, desc="pretrain",
                max_seconds=max_seconds(args))
    return out


def max_seconds(args) -> float | None:
    if args.max_minutes is None:
        return None
    if not args.max_minutes > 0:
        raise SystemExit(f"--max-minutes {args.max_minutes}: expected a positive number of minutes")
    return 60.0 * args.max_minutes


def finetune_config(args, init_cfg, variant: str):
    """The fine-tune variant's config: the init checkpoint's architecture (every field but the variant, so the
    pretrained leaves fit: stem, proprio, sizes) with the privileged probe off, then the --set overrides."""
    import dataclasses
    from train import policy
    return with_set(args, lambda: dataclasses.replace(init_cfg, variant=policy.resolve_variant(variant, args.format),
                                                      aux_privileged=0.0))


def stage_finetune(args, mesh) -> list[str]:
    from train.dataset import DemoDataset
    from train.trainer import load_policy, train_stage
    init = load_policy(args.init or os.path.join(args.run, "pretrain"))
    if args.relative_actions and not init.stats.relative_actions:
        raise SystemExit(f"--relative-actions: the init checkpoint {args.init or os.path.join(args.run, 'pretrain')} "
                         "was trained on absolute actions; fine-tuning keeps its init's action space")
    outs = []
    for variant in args.variant:
        cfg = finetune_config(args, init.cfg, variant)
        dataset = DemoDataset(demos_dir(args), tasks=args.finetune_tasks or args.tasks,
                              tactile_format=cfg.tactile_format if cfg.uses_touch else None,
                              privileged=cfg.reads_privileged)
        out = os.path.join(args.run, f"finetune_{cfg.variant}")
        tcfg = _tcfg(args, "finetune", args.steps if args.stage == "finetune" else args.finetune_steps)
        print(f"[finetune] {cfg.name} {cfg.variant} ({cfg.tactile_mode}, {cfg.tactile_format}, "
              f"{'dual-stream' if cfg.dual_stream else '1:1'}) from {init.meta.get('step')} pretrain steps, "
              f"{tcfg.steps} steps x {tcfg.batch_size}, slow stream {'frozen' if tcfg.freeze_slow else 'trained'} -> {out}")
        train_stage(out, cfg, tcfg, dataset, mesh, init_from=init, progress=not args.no_progress,
                    desc=f"finetune {cfg.variant}", max_seconds=max_seconds(args))
        outs.append(out)
    return outs


def eval_config(args):
    """The EvalConfig of the evaluation flags."""
    from train.evaluate import EvalConfig
    return EvalConfig(episodes=args.episodes, batch=min(args.eval_batch, args.episodes), horizon=args.horizon,
                      exec_steps=args.exec_steps, seed=1000 + args.seed if args.eval_seed is None else args.eval_seed,
                      demo_seed=args.on_demos)


def stage_eval(args, models: list[str] | None = None) -> list[dict]:
    from train.closed_loop import evaluate_models
    from train import policy
    if models is None:
        models = args.models or [f"finetune_{policy.make_config(args.config, v, args.format).variant}" for v in args.variant]
    paths = [os.path.join(args.run, m) if os.path.exists(os.path.join(args.run, m)) else m for m in models]
    ecfg = eval_config(args)
    return evaluate_models(paths, args.eval_tasks, ecfg, os.path.join(args.run, "eval"), touch=args.touch,
                           progress=not args.no_progress)


def setup_jax(args) -> None:
    """Process-wide JAX settings of the CLI (never at import): the persistent compilation cache."""
    if args.compile_cache:
        import jax
        jax.config.update("jax_compilation_cache_dir", os.path.abspath(args.compile_cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def main(argv=None) -> int:
    args = parse_args(argv)
    setup_jax(args)
    os.makedirs(args.run, exist_ok=True)
    timer = Timer(args.run)
    t_all = time.perf_counter()
    mesh = None
    stages = ("demos", "pretrain", "finetune", "eval") if args.stage == "all" else (args.stage,)
    if args.stage == "all" and not args.from_scratch and args.init is None and os.path.isdir(SHIPPED):
        args.init, stages = SHIPPED, ("demos", "finetune", "eval")
        args.tasks = args.tasks or list(args.eval_tasks)
        print(f"[train.main] fine-tuning the shipped pretrained checkpoint {SHIPPED_NAME} (--from-scratch pretrains here)")
    args.tasks = args.tasks or list(ALL_TASKS)
    for stage in stages:
        t0 = time.perf_counter()
        if stage == "demos":
            stage_demos(args)
        elif stage == "pretrain":
            stage_pretrain(args, mesh := mesh or _mesh(args))
        elif stage == "finetune":
            stage_finetune(args, mesh := mesh or _mesh(args))
        else:
            stage_eval(args)
        timer.record(stage, time.perf_counter() - t0)
        print(f"[{stage}] done in {time.perf_counter() - t0:.0f} s")
    if args.stage == "all":
        timer.record("all", time.perf_counter() - t_all)
    print(f"[train.main] {args.stage}: {time.perf_counter() - t_all:.0f} s wall; timings in {timer.path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
