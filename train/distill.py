"""`python -m train.distill`: a few-step student of a checkpoint's flow sampler (issue 16, beyond the paper).

    python -m train.distill --teacher checkpoints/vanilla_sim_small --demos D [D ...] --student-steps 1 \\
        --steps 3000 --batch 32 --out runs/distill1
    python -m train.main eval --models runs/distill1 --eval-tasks pick_place stamp --episodes 200   # serves 1 step

The student starts as the teacher and trains its action expert alone (slow stream and fast encoders frozen) on
`atvla_jax.sampler_distillation.distill_loss`: its K Euler steps against the teacher's N from the same noise, on
the demos' observations (their recorded actions are not used). The student's checkpoint records `euler_steps=K`
as its compute, so eval and serving run it with K steps; `train.serving_accuracy --student` measures its action
error against the teacher's N-step reference. Out folder: the usual stage layout (train/trainer.py).
"""
from __future__ import annotations

import argparse
import os
import sys


def distill(teacher: str, demos: list[str], out: str, *, student_steps: int = 1, teacher_steps: int = 0,
            tasks=None, steps: int = 3000, batch: int = 32, lr: float = 1e-4, seed: int = 0, ckpt_every: int = 0,
            progress: bool = True, max_seconds: float | None = None) -> str:
    """Train the student of `teacher` into `out` (resumes from its checkpoint); returns `out`."""
    import dataclasses

    from atvla_jax.sampler_distillation import distill_loss
    from train import policy, sharding
    from train.config import TrainConfig
    from train.dataset import DemoDataset
    from train.trainer import load_policy, train_stage

    lp = load_policy(teacher)
    cfg = lp.cfg
    teacher_steps = teacher_steps or cfg.flow_steps
    if not 1 <= student_steps < teacher_steps:
        raise ValueError(f"student_steps={student_steps}: expected >= 1 and fewer than the teacher's {teacher_steps}")
    root = demos[0]
    if len(demos) > 1:
        from train.demos import merge
        root = merge(demos, os.path.join(out, "demos"))
    dataset = DemoDataset(root, tasks=tasks, tactile_format=cfg.tactile_format if cfg.uses_touch else None,
                          relative_chunk=cfg.chunk if lp.stats.relative_actions else 0, privileged=cfg.reads_privileged)
    tcfg = TrainConfig(steps=steps, batch_size=batch, lr=lr, warmup_steps=min(100, steps // 10), seed=seed,
                       ckpt_every=ckpt_every, freeze_slow=True)
    teacher_expert = lp.params["expert"]

    def loss_fn(params, batch_, key):
        return distill_loss(params, teacher_expert, batch_, key, cfg, student_steps=student_steps,
                            teacher_steps=teacher_steps)

    serve = dataclasses.replace(lp.compute, euler_steps=student_steps)  # how the student is served
    print(f"[distill] {cfg.name} {cfg.variant} student of {teacher} (step {lp.meta.get('step')}, {lp.weights} "
          f"weights): {student_steps} Euler step(s) against {teacher_steps}, on {dataset.num_episodes} episodes of "
          f"{dataset.tasks}, {steps} steps x {batch}, lr {lr} -> {out}", flush=True)
    train_stage(out, cfg, tcfg, dataset, sharding.make_mesh(0), init_from=lp, progress=progress, desc="distill",
                max_seconds=max_seconds, compute=serve, loss_fn=loss_fn, train_only=("expert/",),
                extra_meta={"distillation": {"teacher": teacher, "teacher_step": lp.meta.get("step"),
                                             "teacher_sha256": lp.meta.get("sha256"), "teacher_steps": teacher_steps,
                                             "student_steps": student_steps}})
    return out


def main(argv=None) -> int:
    import envs_mjx  # noqa: F401  (its XLA:CPU flag must precede JAX's backends)
    p = argparse.ArgumentParser(prog="python -m train.distill", description=__doc__.splitlines()[0])
    p.add_argument("--teacher", required=True, help="checkpoint or stage folder")
    p.add_argument("--demos", nargs="+", required=True, help="demo folder(s) (envs_mjx.generate): the observations")
    p.add_argument("--tasks", nargs="+", default=None, help="default: every task of the demos")
    p.add_argument("--out", required=True)
    p.add_argument("--student-steps", type=int, default=1)
    p.add_argument("--teacher-steps", type=int, default=0, help="0 = the config's flow_steps")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ckpt-every", type=int, default=0)
    p.add_argument("--max-minutes", type=float, default=None)
    p.add_argument("--compile-cache", default=os.environ.get("JAX_COMPILATION_CACHE_DIR", ".jax_cache"))
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    for d in args.demos:
        if not os.path.exists(os.path.join(d, "manifest.json")):
            p.error(f"--demos {d}: no manifest.json (make demos with python -m envs_mjx.generate)")
    from train.main import setup_jax
    setup_jax(args)  # the persistent compilation cache, as train.main sets it
    try:
        distill(args.teacher, args.demos, args.out, student_steps=args.student_steps, teacher_steps=args.teacher_steps,
                tasks=args.tasks, steps=args.steps, batch=args.batch, lr=args.lr, seed=args.seed,
                ckpt_every=args.ckpt_every, progress=not args.no_progress,
                max_seconds=None if args.max_minutes is None else 60 * args.max_minutes)
    except ValueError as e:
        raise SystemExit(f"train.distill: {e}") from e
    return 0


if __name__ == "__main__":
    sys.exit(main())
