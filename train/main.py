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

from atvla_jax.config import TACTILE_FORMATS  # the model's list (a constant: no JAX is imported for it)
from envs_mjx.tasks import TASK_NAMES as ALL_TASKS  # the registry's list of the tasks

STAGES = ("all", "demos", "pretrain", "finetune", "eval")
# the pretrained vanilla VLA the repo ships (checkpoints/README.md), found from the repo root whatever the cwd
SHIPPED_NAME = "checkpoints/vanilla_sim_small"
SHIPPED = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), SHIPPED_NAME)

# Defaults of the no-argument run, sized for 2 shared CPU cores in <= 20 minutes.
DEFAULTS = {"config": "sim_small", "run": "runs/default", "demo_episodes": 8, "eval_tasks": ["stamp", "pick_place"],
            "episodes": 32, "eval_batch": 32}
# The closed loop's chunk schedule: 16 actions per chunk while both grippers are free, 1 while one holds (re-plan every
# step in contact; the plan switch; docs/results.md, "A grip-aware chunk schedule" and "Re-planning every step while
# holding"). `--exec-steps-held` defaults to it when `--exec-steps` is larger.
DEFAULT_HELD = 1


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
    g.add_argument("--compute", nargs="+", default=[], metavar="FIELD=VALUE",
                   help="how training computes the model (atvla_jax.config.Compute), e.g. --compute dtype=bfloat16 "
                        "unroll_steps=true; no part of the checkpoint: a run resumes with other options")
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
    g.add_argument("--contact-query", default="tactile+state", choices=["tactile+state", "tactile"],
                   help="the gated variants' action query in contact: tactile+state = the tactile token plus the state "
                        "token (the recipe, default: keeps proprioception in contact; docs/paper.md, the +state rows); "
                        "tactile = the paper's switch, the tactile token replaces the state token (train.paper's rows)")
    g.add_argument("--format", default=None, choices=TACTILE_FORMATS,
                   help="tactile format; picks the variant with the same components and this format (Ex3 -> Ex5/Ex7)")
    g.add_argument("--finetune-tasks", nargs="+", default=None, help="fine-tune on these tasks (default: --tasks)")
    g.add_argument("--train-slow", action="store_true", help="fine-tune the slow stream too (default: frozen)")
    g.add_argument("--init", default=None, help="pretrained checkpoint or stage folder (default: RUN/pretrain; the "
                   f"`all` run: the shipped {SHIPPED_NAME} unless --from-scratch); with the `pretrain` stage: "
                   "warm-start pretraining from it")
    g.add_argument("--from-scratch", action="store_true",
                   help="`all`: the whole story from demos on (pretrain here) instead of fine-tuning the shipped checkpoint")
    g.add_argument("--relative-actions", action="store_true",
                   help="pretrain on pose targets relative to the current state (train.action_space); "
                        "fine-tuning inherits the choice from its init checkpoint")
    g.add_argument("--action-norm", default="dim", choices=["dim", "chunk_step"],
                   help="pretrain: normalize the (relative) action chunks per dimension (dim, default) or per chunk "
                        "step and dimension (chunk_step: the first steps of a chunk get their own, smaller std; "
                        "train/normalization.py); fine-tuning inherits the choice from its init checkpoint")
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
    g.add_argument("--scenes", default=None, metavar="DIR",
                   help="pretrain: co-train the privileged probe on these rendered scenes (python -m envs_mjx.scenes; "
                        "train/grounding.py), --grounding-batch of them per step")
    g.add_argument("--grounding-batch", type=int, default=None, metavar="N",
                   help="scenes per step with --scenes (default: half the batch)")
    g.add_argument("--aug-shift", type=int, default=None, metavar="PIXELS",
                   help="random shift of each camera image by up to this many pixels, edge-padded (default: off)")
    g.add_argument("--state-noise", type=float, default=None, metavar="STD",
                   help="std of Gaussian noise added to the normalized state in training (default: off)")
    g.add_argument("--state-dropout", type=float, default=None, metavar="P",
                   help="probability per sample of zeroing the whole normalized state in training (default: off)")
    g.add_argument("--successful-demos", action="store_true",
                   help="pretrain only on the demos whose oracle reached every sub-stage (train.dataset.successful_only; "
                        "for DART demos, which fail part of their contact phases; default: every finite demo)")
    g.add_argument("--dart-until-grasp", action="store_true",
                   help="DART demos (shards of a folder made with --action-noise) keep only their frames before the "
                        "first sub-stage, clean demos whole (train.dataset.dart_until_grasp; --demos a merge of both "
                        "kinds)")
    g = p.add_argument_group("evaluation")
    g.add_argument("--models", nargs="+", default=None,
                   help="stage folders under RUN (or paths) to evaluate (default: the fine-tuned variants; add `pretrain` "
                        "for the vanilla pretrained model, at one more compile per task)")
    g.add_argument("--eval-tasks", nargs="+", default=DEFAULTS["eval_tasks"], help="tasks evaluated closed loop")
    g.add_argument("--episodes", type=int, default=DEFAULTS["episodes"], help="closed-loop episodes per task and touch mode")
    g.add_argument("--eval-batch", type=int, default=DEFAULTS["eval_batch"], help="episodes per jitted rollout (vmap width)")
    g.add_argument("--horizon", type=int, default=0, help="control steps per episode (0 = the task's horizon)")
    g.add_argument("--exec-steps", type=int, default=16,
                   help="actions executed from each fresh chunk while both grippers are free (default 16; 1 = re-plan "
                        "every step; docs/results.md measures 1, 4, 8, 12, 16)")
    g.add_argument("--temporal-ensemble", type=float, default=None, metavar="K",
                   help="ACT's temporal ensembling (train/temporal_ensemble.py): re-plan every step and execute the "
                        "mean of all chunks' predictions, weights exp(-K * i) from the oldest; needs --exec-steps 1")
    g.add_argument("--samples", type=int, default=1, metavar="K",
                   help="noise samples drawn for each planned chunk and averaged into the one executed (default 1: "
                        "one draw; K > 1 costs K fast-stream passes per plan)")
    g.add_argument("--exec-steps-held", type=int, default=None, metavar="K",
                   help="actions executed per chunk while a gripper holds something (its measured closure trails the "
                        "command: proprioception only); default 1 when --exec-steps is larger, so the default run "
                        "executes 16 free / re-plans every step while holding; 0 = off (every chunk executes "
                        "--exec-steps)")
    g.add_argument("--held-switch", default="plan", choices=["plan", "tick"],
                   help="with --exec-steps-held, when the grip sets the budget: plan = each chunk's, when it is "
                        "planned (a grasp closing mid-chunk does not cut it short; default); tick = at every tick")
    g.add_argument("--touch", nargs="+", default=None, choices=["with", "zeros", "dropout"],
                   help="touch conditions at inference (default: all three)")
    g.add_argument("--eval-seed", type=int, default=None, metavar="S",
                   help="seed of the closed-loop episodes (reset and policy keys; default: 1000 + --seed)")
    g.add_argument("--on-demos", type=int, default=None, metavar="SEED",
                   help="reset episode i from demo i's key of `envs_mjx.generate --seed SEED` (the training scenes: "
                        "the memorize rung; policy keys still come from --eval-seed)")
    g.add_argument("--video", type=int, default=0, metavar="N",
                   help="also write N episode videos per task and model to RUN/eval/videos (train/video.py; one more "
                        "compile per task and model)")
    g.add_argument("--video-view", default="auto", choices=["auto", "raycast", "mujoco", "off"],
                   help="the videos' third-person panel (envs_mjx/third_person.py): our ray caster (any machine), "
                        "MuJoCo's GL renderer, or auto = MuJoCo when MUJOCO_GL is egl/osmesa/glfw and works (default)")
    return validate(p.parse_args(argv), p)


def held_budget(exec_steps: int, exec_steps_held: int | None, temporal_ensemble: float | None) -> int | None:
    """The grip-aware schedule's held budget from the flags (None = the fixed schedule): `--exec-steps-held K` as given,
    0 = off, unset = DEFAULT_HELD when `--exec-steps` is larger (docs/results.md: 16 free lifts grasps; re-planning
    every step while holding lifts stamp's and unzip's contact stages), else off (a held budget of `--exec-steps` or more is the fixed schedule), as it is under
    ACT's temporal ensembling, which re-plans every step."""
    if exec_steps_held is None:
        return DEFAULT_HELD if temporal_ensemble is None and exec_steps > DEFAULT_HELD else None
    return exec_steps_held or None


def validate(args, p: argparse.ArgumentParser) -> argparse.Namespace:
    """Every argument checked before any work (demos, compiles, folders): `p.error` exits naming the flag, the value
    and what is allowed (issue 14)."""
    import math
    from train import policy
    counts = {"--devices": (args.devices, 0), "--seed": (args.seed, 0), "--demo-episodes": (args.demo_episodes, 1),
              "--pretrain-steps": (args.pretrain_steps, 1), "--finetune-steps": (args.finetune_steps, 1),
              "--steps": (args.steps, 1), "--batch": (args.batch, 1), "--ckpt-every": (args.ckpt_every, 0),
              "--aug-shift": (args.aug_shift, 0), "--episodes": (args.episodes, 1), "--eval-batch": (args.eval_batch, 1),
              "--grounding-batch": (args.grounding_batch, 1),
              "--horizon": (args.horizon, 0), "--exec-steps": (args.exec_steps, 1),
              "--exec-steps-held": (args.exec_steps_held, 0), "--eval-seed": (args.eval_seed, 0),
              "--on-demos": (args.on_demos, 0), "--video": (args.video, 0), "--samples": (args.samples, 1)}
    for flag, (value, low) in counts.items():
        if value is not None and value < low:
            p.error(f"{flag} {value}: expected an integer >= {low}")
    numbers = {"--lr": (args.lr, lambda x: x > 0, "> 0"), "--max-minutes": (args.max_minutes, lambda x: x > 0, "> 0"),
               "--ema": (args.ema, lambda x: 0 <= x < 1, "in [0, 1)"),
               "--state-noise": (args.state_noise, lambda x: x >= 0, ">= 0"),
               "--state-dropout": (args.state_dropout, lambda x: 0 <= x < 1, "in [0, 1)"),
               "--temporal-ensemble": (args.temporal_ensemble, lambda x: x >= 0, ">= 0")}
    for flag, (value, ok, allowed) in numbers.items():
        if value is not None and not (math.isfinite(value) and ok(value)):
            p.error(f"{flag} {value}: expected a finite number {allowed}")
    if args.temporal_ensemble is not None and args.exec_steps != 1:
        p.error(f"--temporal-ensemble re-plans every control step: pass --exec-steps 1 (got {args.exec_steps})")
    if args.temporal_ensemble is not None and args.exec_steps_held:
        p.error("--temporal-ensemble and --exec-steps-held are two chunk schedules: pass one")
    if args.action_norm == "chunk_step" and args.plain and not args.relative_actions:
        p.error("--action-norm chunk_step normalizes relative chunks per step: --plain pretrains on absolute actions "
                "unless --relative-actions")
    args.exec_steps_held = held_budget(args.exec_steps, args.exec_steps_held, args.temporal_ensemble)
    configs = sorted(policy.model_config_lib.CONFIGS)
    if args.config not in configs:
        p.error(f"--config {args.config!r}: expected one of {', '.join(configs)}")
    for variant in args.variant:
        try:
            policy.resolve_variant(variant, args.format)
        except ValueError as e:
            p.error(f"--variant: {e}")
    for flag, names in (("--tasks", args.tasks), ("--finetune-tasks", args.finetune_tasks),
                        ("--eval-tasks", args.eval_tasks)):
        bad = [t for t in names or [] if t not in ALL_TASKS]
        if bad:
            p.error(f"{flag} {' '.join(bad)}: unknown task; expected some of {', '.join(ALL_TASKS)}")
    from train.config import RECIPE_MODEL
    try:  # the --set overrides on the pretrain config and on each fine-tune variant's
        policy.with_overrides(policy.make_config(args.config, "Ex0", **({} if args.plain else RECIPE_MODEL)), args.set)
        for variant in args.variant:
            policy.with_overrides(policy.make_config(args.config, variant, args.format), args.set)
    except ValueError as e:
        p.error(f"--set: {e}")
    try:
        compute_of(args)
    except SystemExit as e:
        p.error(str(e))
    _validate_paths(args, p)
    training = [s for s in ("pretrain", "finetune") if args.stage in ("all", s)]
    if training:
        import jax
        have = jax.local_device_count()
        n = args.devices or have
        if n > have:
            p.error(f"--devices {args.devices}: only {have} local device(s)")
        for stage in training:
            try:
                tcfg = _tcfg(args, stage, args.steps if args.stage == stage else getattr(args, f"{stage}_steps"))
            except SystemExit as e:
                p.error(str(e))
            if tcfg.batch_size % n:
                p.error(f"--batch {tcfg.batch_size}: expected a multiple of the {n} devices of the mesh (--devices)")
    return args


def _validate_paths(args, p) -> None:
    """Run folder, demo folder, init checkpoint and evaluated models exist (or can be made) before any work."""
    def creatable(path):  # a folder that exists, or whose nearest existing ancestor is a writable folder
        path = os.path.abspath(path)
        while not os.path.exists(path):
            path = os.path.dirname(path)
        return os.path.isdir(path) and os.access(path, os.W_OK)

    if os.path.exists(args.run) and not os.path.isdir(args.run):
        p.error(f"--run {args.run}: exists and is not a folder")
    if not creatable(args.run):
        p.error(f"--run {args.run}: cannot be created (no writable folder above it)")
    demos = demos_dir(args)
    manifest = os.path.join(demos, "manifest.json")
    what = f"--demos {args.demos}" if args.demos else f"demo folder {demos}"
    if args.stage in ("pretrain", "finetune"):
        if not os.path.isfile(manifest):
            p.error(f"{what}: no manifest.json there (make demos first: `python -m train.main demos --run {args.run}`, "
                    "or pass --demos DIR of an existing demo folder)")
        with open(manifest) as f:
            have = json.load(f).get("tasks", [])
        for flag, names in (("--tasks", args.tasks), ("--finetune-tasks", args.finetune_tasks)):
            missing = [t for t in names or [] if t not in have]
            if missing:
                p.error(f"{flag} {' '.join(missing)}: not in the demos of {demos} (tasks: {', '.join(have)})")
    elif args.stage in ("all", "demos") and not os.path.isfile(manifest):
        if (os.path.exists(demos) and not os.path.isdir(demos)) or not creatable(demos):
            p.error(f"{what}: not a folder the demos can be written to")
    if args.init is not None:
        from train import checkpoint
        init = os.path.join(args.init, "ckpt") if os.path.isdir(os.path.join(args.init, "ckpt")) else args.init
        if not (os.path.isfile(os.path.join(init, "meta.json")) or checkpoint.latest(init)):
            p.error(f"--init {args.init}: no checkpoint there (expected a stage folder with ckpt/step_N/ or a "
                    "checkpoint folder with meta.json)")
    if args.stage == "finetune" and args.init is None and not os.path.isdir(os.path.join(args.run, "pretrain")):
        p.error(f"finetune: no {os.path.join(args.run, 'pretrain')} to start from (pretrain first, or pass --init PATH, "
                f"e.g. --init {SHIPPED_NAME})")
    if args.stage == "eval":
        from train import policy
        models = args.models or [f"finetune_{policy.resolve_variant(v, args.format)}" for v in args.variant]
        missing = [m for m in models if not (os.path.exists(os.path.join(args.run, m)) or os.path.exists(m))]
        if missing:
            p.error(f"--models {' '.join(missing)}: neither a folder under --run {args.run} nor a path"
                    + ("" if args.models else " (the default: the fine-tuned --variant stages)"))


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
    cfg = build()  # not under the try: an error of --config / --variant is not one of --set (validate checks them)
    try:
        return policy.with_overrides(cfg, args.set)
    except ValueError as e:
        raise SystemExit(f"--set: {e}") from e


def compute_of(args):
    """The `config.Compute` of --compute (a bad field or value exits naming it)."""
    from train import policy
    try:
        return policy.with_overrides(policy.COMPUTE, args.compute)
    except ValueError as e:
        raise SystemExit(f"--compute: {e}") from e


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
    if stage == "pretrain" and args.scenes:
        batch = over.get("batch_size") or preset(args.config, stage).batch_size
        over["grounding_batch"] = args.grounding_batch or max(1, batch // 2)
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
    from train.dataset import DemoDataset, dart_until_grasp, successful_only
    from train.trainer import train_stage
    cfg = model_config(args, "Ex0")
    per_step = args.action_norm == "chunk_step"  # validate() has refused it with absolute actions
    if args.successful_demos and args.dart_until_grasp:
        raise SystemExit("--successful-demos and --dart-until-grasp are two cuts of the demos: pass one")
    keep = dict(extra_fields=("stage",), select=successful_only) if args.successful_demos else \
        dict(extra_fields=("stage", "noisy"), select=dart_until_grasp) if args.dart_until_grasp else {}
    dataset = DemoDataset(demos_dir(args), tasks=args.tasks, tactile_format=None,
                          relative_chunk=cfg.chunk if relative_actions(args) else 0,
                          privileged=cfg.reads_privileged, per_step_stats=per_step, **keep)
    if args.successful_demos or args.dart_until_grasp:
        print(f"[pretrain] --{'successful-demos' if args.successful_demos else 'dart-until-grasp'}: "
              f"{dataset.num_episodes} of {dataset.num_read} episodes kept", flush=True)
    out = os.path.join(args.run, "pretrain")
    tcfg = _tcfg(args, "pretrain", args.steps if args.stage == "pretrain" else args.pretrain_steps)
    grounding = None
    if args.scenes:
        from train.grounding import GroundingSource
        if not cfg.aux_privileged:
            raise SystemExit("--scenes co-trains the privileged probe: use the recipe (not --plain) or "
                             "--set aux_privileged=1")
        grounding = GroundingSource(args.scenes, dataset.tasks, cfg.image_size)
        print(f"[pretrain] grounding co-training: {tcfg.grounding_batch} of {grounding.num_scenes} scenes "
              f"({args.scenes}) per step", flush=True)
    print(f"[pretrain] {cfg.name} Ex0{'' if args.plain else ' (recipe)'}, "
          f"{'relative' if relative_actions(args) else 'absolute'} actions"
          f"{' (normalized per chunk step)' if per_step else ''}, on {len(dataset.tasks)} tasks "
          f"({dataset.num_episodes} episodes), "
          f"{tcfg.steps} steps x {tcfg.batch_size} on {mesh.size} device(s) -> {out}")
    init = None
    if args.stage == "pretrain" and args.init:  # warm start: every matching leaf, and the init's norm stats
        from train.trainer import load_policy
        init = load_policy(args.init)
        if init.stats.per_step != per_step:
            per, flag = ("chunk step", "chunk_step") if init.stats.per_step else ("dimension", "dim")
            raise SystemExit(f"--init {args.init} normalizes its actions per {per} and a warm start keeps its "
                             f"stats: pass --action-norm {flag}")
        print(f"[pretrain] warm start from {args.init} (step {init.meta.get('step')}, {init.weights} weights)")
    train_stage(out, cfg, tcfg, dataset, mesh, progress=not args.no_progress, desc="pretrain",
                max_seconds=max_seconds(args), grounding=grounding, init_from=init, compute=compute_of(args),
                extra_meta={"demos_kept": "successful"} if args.successful_demos else
                {"demos_kept": "dart_until_grasp"} if args.dart_until_grasp else None)
    return out


def max_seconds(args) -> float | None:
    """--max-minutes in seconds (validate() has checked it is a positive number)."""
    return None if args.max_minutes is None else 60.0 * args.max_minutes


def finetune_config(args, init_cfg, variant: str):
    """The fine-tune variant's config: the init checkpoint's architecture (every field but the variant, so the
    pretrained leaves fit: stem, proprio, sizes) with the privileged probe off and the --contact-query, then the
    --set overrides."""
    import dataclasses
    from train import policy
    return with_set(args, lambda: dataclasses.replace(init_cfg, variant=policy.resolve_variant(variant, args.format),
                                                      aux_privileged=0.0,
                                                      keep_state_in_contact=args.contact_query == "tactile+state"))


def stage_finetune(args, mesh) -> list[str]:
    from train.dataset import DemoDataset
    from train.policy import variant_name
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
        print(f"[finetune] {cfg.name} {variant_name(cfg)} ({cfg.tactile_mode}, {cfg.tactile_format}, "
              f"{'dual-stream' if cfg.dual_stream else '1:1'}) from {init.meta.get('step')} pretrain steps, "
              f"{tcfg.steps} steps x {tcfg.batch_size}, slow stream {'frozen' if tcfg.freeze_slow else 'trained'} -> {out}")
        train_stage(out, cfg, tcfg, dataset, mesh, init_from=init, progress=not args.no_progress,
                    desc=f"finetune {cfg.variant}", max_seconds=max_seconds(args), compute=compute_of(args))
        outs.append(out)
    return outs


def eval_config(args):
    """The EvalConfig of the evaluation flags."""
    from train.evaluate import EvalConfig
    return EvalConfig(episodes=args.episodes, batch=min(args.eval_batch, args.episodes), horizon=args.horizon,
                      exec_steps=args.exec_steps, seed=1000 + args.seed if args.eval_seed is None else args.eval_seed,
                      demo_seed=args.on_demos, temporal_ensemble=args.temporal_ensemble,
                      exec_steps_held=args.exec_steps_held, held_switch=args.held_switch, samples=args.samples)


def stage_eval(args, models: list[str] | None = None) -> list[dict]:
    from train.closed_loop import evaluate_models
    from train import policy
    if models is None:
        models = args.models or [f"finetune_{policy.make_config(args.config, v, args.format).variant}" for v in args.variant]
    paths = [os.path.join(args.run, m) if os.path.exists(os.path.join(args.run, m)) else m for m in models]
    ecfg = eval_config(args)
    return evaluate_models(paths, args.eval_tasks, ecfg, os.path.join(args.run, "eval"), touch=args.touch,
                           progress=not args.no_progress, video=args.video, video_view=args.video_view,
                           compute=tuple(args.compute))


def setup_jax(args) -> None:
    """Process-wide JAX settings of the CLI (never at import): the persistent compilation cache."""
    if args.compile_cache:
        import jax
        jax.config.update("jax_compilation_cache_dir", os.path.abspath(args.compile_cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def main(argv=None) -> int:
    import envs_mjx  # noqa: F401  (its XLA:CPU flag must precede JAX's backends, which validating --devices starts)
    args = parse_args(argv)
    setup_jax(args)
    timer = Timer(args.run)  # RUN is made by the first stage that writes to it: a failing call leaves no empty one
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
