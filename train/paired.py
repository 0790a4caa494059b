"""Paired statistics for two models evaluated on the same episodes (same reset keys: `train.evaluate.episode_keys`).

An outcome is a bool per episode (a sub-stage reached or not). With `a`, `b` `[N]` (or `[S, N]`: S training seeds of
each model, every seed on the same N episodes):
- `paired_bootstrap_ci(a, b)`: the 95% percentile interval of mean(a) - mean(b), resampling episodes with
  replacement and keeping each episode's pair together (with seeds: seeds and episodes both resampled, a two-level
  bootstrap, so the interval covers the spread between training runs too);
- `mcnemar_exact(n10, n01)`: the two-sided exact McNemar test: under "A and B succeed equally often" the discordant
  episodes split as Binomial(n10 + n01, 1/2);
- `paired_difference(a, b)`: both, with the rates, their Wilson intervals and the discordant counts, as one record.

    python -m train.paired A/eval.json B/eval.json   # every task and sub-stage both evals hold, A - B, paired

(two `train.main eval` outputs of the same episodes: same eval seed and episode count; each eval.json keeps its
episodes' `stages_reached`). Same reset keys are the same episodes only under the same physics: a task whose physics
was revised between the two evals (`TaskSpec.physics`, recorded in each summary since 2026-12-21) is refused, unless
`--across-physics` says that the comparison is of the revision itself (then the revisions are printed).
"""
from __future__ import annotations

import math

import numpy as np

from train.wilson import wilson_interval

RESAMPLES = 10_000


def mcnemar_exact(n10: int, n01: int) -> float:
    """Two-sided exact McNemar p-value of `n10` episodes won by A only and `n01` by B only (1.0 when none differ)."""
    if n10 < 0 or n01 < 0:
        raise ValueError(f"discordant counts must be >= 0, got {n10}, {n01}")
    n, k = n10 + n01, min(n10, n01)
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1))  # exact integers: P(X <= k) = tail / 2^n
    return min(1.0, 2 * tail / 2**n)


def _as_runs(x) -> np.ndarray:
    x = np.asarray(x)
    if x.ndim not in (1, 2):
        raise ValueError(f"outcomes must be [N] or [seeds, N], got shape {x.shape}")
    return x.astype(bool).reshape((1, -1) if x.ndim == 1 else x.shape)


def _check_pair(a, b) -> tuple[np.ndarray, np.ndarray]:
    a, b = _as_runs(a), _as_runs(b)
    if a.shape[1] != b.shape[1] or a.shape[1] == 0:
        raise ValueError(f"paired outcomes need the same episodes: shapes {a.shape} and {b.shape}")
    if a.shape[0] != b.shape[0] and 1 not in (a.shape[0], b.shape[0]):
        raise ValueError(f"seeds of A ({a.shape[0]}) and B ({b.shape[0]}) differ; pass one seed for either, or as many")
    return a, b


def paired_bootstrap_ci(a, b, resamples: int = RESAMPLES, level: float = 0.95, seed: int = 0) -> tuple[float, float]:
    """Percentile interval of mean(a) - mean(b) over paired resamples (episodes; and seeds when `[S, N]`)."""
    a, b = _check_pair(a, b)
    seeds = max(a.shape[0], b.shape[0])
    a, b = np.broadcast_to(a, (seeds, a.shape[1])), np.broadcast_to(b, (seeds, b.shape[1]))
    d = a.astype(np.float64) - b.astype(np.float64)  # [S, N]: the per-episode differences
    rng = np.random.default_rng(seed)
    n = d.shape[1]
    out = np.empty(resamples)
    for start in range(0, resamples, 1000):  # blocks bound the [R, S, N] index arrays
        r = min(1000, resamples - start)
        runs = rng.integers(seeds, size=(r, seeds)) if seeds > 1 else np.zeros((r, 1), np.int64)
        episodes = rng.integers(n, size=(r, n))
        out[start:start + r] = d[runs[:, :, None], episodes[:, None, :]].mean(axis=(1, 2))
    alpha = (1.0 - level) / 2
    lo, hi = np.quantile(out, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def paired_difference(a, b, resamples: int = RESAMPLES, seed: int = 0) -> dict:
    """One record of the comparison of A with B on the same episodes: rates with Wilson 95% intervals (pooled over
    seeds), the difference with its paired bootstrap 95% interval, the discordant counts (pooled over seeds) and
    McNemar's exact p; with several seeds also each seed's difference and their std (the spread)."""
    a, b = _check_pair(a, b)
    seeds = max(a.shape[0], b.shape[0])
    aa, bb = np.broadcast_to(a, (seeds, a.shape[1])), np.broadcast_to(b, (seeds, b.shape[1]))
    n10, n01 = int(np.sum(aa & ~bb)), int(np.sum(~aa & bb))
    lo, hi = paired_bootstrap_ci(a, b, resamples=resamples, seed=seed)
    out = {"episodes": int(a.shape[1]), "seeds_a": int(a.shape[0]), "seeds_b": int(b.shape[0])}
    for name, x in (("a", a), ("b", b)):
        out[f"rate_{name}"] = float(x.mean())
        out[f"ci95_{name}"] = list(wilson_interval(int(x.sum()), int(x.size)))
    per_seed = (aa.mean(1) - bb.mean(1)).tolist()
    out.update(diff=out["rate_a"] - out["rate_b"], ci95=[lo, hi], a_only=n10, b_only=n01,
               p_mcnemar=mcnemar_exact(n10, n01), diff_per_seed=per_seed,
               diff_seed_std=float(np.std(per_seed, ddof=1)) if seeds > 1 else None)
    return out


def first_eval_tasks(path: str) -> dict:
    """{task: {mode: summary}} of the first model of a `train.main eval` eval.json, or of a `scripts/gpu_eval.sh`
    eval_all.json ({task: that task's eval.json}, one process per task: their tasks merged; its "servo_gain", where
    `scripts/gpu_practitioner.sh` adds the row's `train.servo_gain`, is not a task)."""
    import json
    with open(path) as f:
        ev = json.load(f)
    if "evals" in ev:
        return ev["evals"][0]["tasks"]
    ev = {k: v for k, v in ev.items() if k != "servo_gain"}
    if ev and all(isinstance(v, dict) and "evals" in v for v in ev.values()):
        return {t: modes for v in ev.values() for t, modes in v["evals"][0]["tasks"].items()}
    raise ValueError(f"{path}: neither a train.main eval.json ('evals') nor a gpu_eval.sh eval_all.json")


def eval_physics(path: str) -> dict:
    """{task: physics revision} of an eval (`first_eval_tasks`); None for a task whose summaries predate the record
    (their revision is not known)."""
    return {task: next(iter(modes.values()), {}).get("physics") for task, modes in first_eval_tasks(path).items()}


def physics_mismatch(a: dict, b: dict) -> dict:
    """{task: (revision in A, revision in B)} of the tasks both hold whose recorded physics revisions differ (a
    task unrecorded on either side is not a mismatch: its revision is not known)."""
    return {t: (a[t], b[t]) for t in a if t in b and None not in (a[t], b[t]) and a[t] != b[t]}


def eval_outcomes(path: str) -> dict:
    """{(task, mode, stage name): [N] bool} of an eval (`first_eval_tasks`: its first model), from each summary's
    per-episode `stages_reached`."""
    out = {}
    for task, modes in first_eval_tasks(path).items():
        for mode, summ in modes.items():
            if "stages_reached" not in summ:
                raise ValueError(f"{path}: {task}/{mode} has no per-episode outcomes (an eval from before they were "
                                 "kept): evaluate again")
            reached = np.asarray(summ["stages_reached"])
            for j, stage in enumerate(summ["stages"]):
                out[(task, mode, stage["name"])] = reached > j
    return out


def main(argv=None) -> int:
    import argparse
    import json
    p = argparse.ArgumentParser(prog="python -m train.paired", description="A - B on the same episodes, per task and "
                                "sub-stage: rates, the paired bootstrap 95% interval and McNemar's exact p")
    p.add_argument("a", help="eval.json of A (train.main eval; or a scripts/gpu_eval.sh eval_all.json)")
    p.add_argument("b", help="eval.json of B, the same episodes")
    p.add_argument("--json", default=None)
    p.add_argument("--across-physics", action="store_true", help="pair a task's episodes across a revision of its "
                   "physics (the comparison is of the revision itself)")
    args = p.parse_args(argv)
    try:
        mismatch = physics_mismatch(eval_physics(args.a), eval_physics(args.b))
        if mismatch and not args.across_physics:
            raise ValueError("the physics of " + ", ".join(f"{t} (revision {ra} in A, {rb} in B)" for t, (ra, rb) in
                             mismatch.items()) + " differs: the same reset keys are not the same episodes; evaluate "
                             "both under one revision, or pass --across-physics to compare the revisions")
        for t, (ra, rb) in mismatch.items():
            print(f"train.paired: {t} paired across its physics revisions {ra} (A) and {rb} (B)")
        a, b = eval_outcomes(args.a), eval_outcomes(args.b)
        rows = [{"task": k[0], "mode": k[1], "stage": k[2], **paired_difference(a[k], b[k])} for k in a if k in b]
    except ValueError as e:
        raise SystemExit(f"train.paired: {e}") from e
    if not rows:
        raise SystemExit(f"train.paired: {args.a} and {args.b} share no task and touch mode")
    print(f"{'task':12s} {'mode':6s} {'stage':10s} {'A':>6s} {'B':>6s} {'A - B':>7s} {'paired 95% CI':>17s} "
          f"{'A only':>6s} {'B only':>6s} {'McNemar p':>9s}")
    for r in rows:
        print(f"{r['task']:12s} {r['mode']:6s} {r['stage']:10s} {r['rate_a']:6.3f} {r['rate_b']:6.3f} {r['diff']:+7.3f} "
              f"[{r['ci95'][0]:+.3f}, {r['ci95'][1]:+.3f}] {r['a_only']:6d} {r['b_only']:6d} {r['p_mcnemar']:9.3g}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"a": args.a, "b": args.b, "rows": rows,
                       **({"across_physics": {t: list(r) for t, r in mismatch.items()}} if mismatch else {})}, f, indent=1)
    return 0


if __name__ == "__main__":
    import sys
    sys.exit(main())
