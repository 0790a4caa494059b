"""The summary figure of a closed-loop evaluation: success per sub-stage with 95% Wilson CIs, per model.

    python -m train.eval_figure RUN/eval/eval.json [--out RUN/eval/summary.png]

One panel per task; along x its sub-stages (a stage counts only when every earlier one was reached, so the last
is overall success, as in `train.report`); one bar colour per model, and per touch mode when a model was
evaluated under several (`with`, `zeros`, `dropout`, ...); error bars are the 95% Wilson intervals stored in
eval.json. `train.closed_loop.evaluate_models` writes it next to eval.json after every eval.
"""
from __future__ import annotations

import argparse
import json
import os
import sys


def _series(evals: list[dict]) -> tuple[list[str], list[tuple[str, dict]]]:
    """(tasks in order of appearance, [(series label, {task: summary})]) with a series per (model, touch mode)."""
    tasks, series = [], []
    several = any(len(modes) > 1 for e in evals for modes in e.get("tasks", {}).values())
    for e in evals:
        per_mode = {}
        for task, modes in e.get("tasks", {}).items():
            if task not in tasks:
                tasks.append(task)
            for mode, summary in modes.items():
                per_mode.setdefault(mode, {})[task] = summary
        for mode, by_task in per_mode.items():
            series.append((f"{e.get('label', '?')} / touch: {mode}" if several else e.get("label", "?"), by_task))
    return tasks, series


def summary_figure(evals: list[dict], out: str, title: str = "") -> str:
    """Draw `evals` (eval.json's "evals": [{"label", "tasks": {task: {mode: {"stages": [{"name", "rate",
    "ci95", "episodes"}, ...]}}}}]) into the PNG `out`; returns `out`. Raises ValueError on no results."""
    if not isinstance(evals, list) or not evals:
        raise ValueError("no evaluations to draw: eval.json's \"evals\" is empty (did the eval run any model?)")
    tasks, series = _series(evals)
    if not tasks or not series:
        raise ValueError("no results to draw: every evaluation in eval.json has an empty \"tasks\"")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    widths = [max(len(s["stages"]) for _, by in series for t, s in by.items() if t == task) for task in tasks]
    fig, axes = plt.subplots(1, len(tasks), figsize=(max(5.0, 1.2 + sum(1.0 + 0.35 * len(series) * w for w in widths)), 3.8),
                             squeeze=False, gridspec_kw={"width_ratios": widths})
    colours = plt.get_cmap("tab10" if len(series) <= 10 else "tab20").colors
    bar = 0.8 / len(series)
    for ax, task in zip(axes[0], tasks):
        names = []
        for j, (label, by_task) in enumerate(series):
            summary = by_task.get(task)
            if summary is None:
                continue
            stages = summary["stages"]
            names = names if len(names) >= len(stages) else [s["name"] for s in stages]
            rate = np.array([s["rate"] for s in stages], float)
            lo, hi = np.array([s["ci95"] for s in stages], float).T
            x = np.arange(len(stages)) - 0.4 + bar * (j + 0.5)
            ax.bar(x, rate, bar * 0.92, color=colours[j % len(colours)], label=label if ax is axes[0][0] else None)
            ax.errorbar(x, rate, yerr=[np.maximum(rate - lo, 0), np.maximum(hi - rate, 0)], fmt="none",
                        ecolor="k", elinewidth=0.8, capsize=2)
            for xi, h, st in zip(x, hi, stages):  # the counts, so that a zero bar still reads
                ax.text(xi, min(h + 0.02, 1.0), str(st.get("successes", "")), ha="center", va="bottom", fontsize=6)
        n = {s["stages"][0]["episodes"] for _, by in series for t, s in by.items() if t == task and s["stages"]}
        ax.set_xticks(np.arange(len(names)), [f"{s} ->" if i < len(names) - 1 else s for i, s in enumerate(names)],
                      fontsize=8)
        ax.set_ylim(0, 1.05)
        ax.set_title(f"{task} ({'/'.join(str(v) for v in sorted(n))} episodes)", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
        ax.tick_params(axis="y", labelsize=8)
    axes[0][0].set_ylabel("success rate (95% Wilson CI)", fontsize=8)
    # every series' handle: the first panel may lack a series that ran only on later tasks
    handles = [plt.Rectangle((0, 0), 1, 1, color=colours[j % len(colours)]) for j in range(len(series))]
    fig.legend(handles, [label for label, _ in series], loc="lower center", ncol=min(len(series), 3), fontsize=7,
               frameon=False)
    fig.suptitle(title or "closed-loop success per sub-stage\n(a stage counts when all earlier ones were reached)",
                 fontsize=9)
    rows = -(-len(series) // 3)
    fig.tight_layout(rect=(0, 0.04 + 0.04 * rows, 1, 1))
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def figure_of_file(path: str, out: str | None = None) -> str:
    """eval.json at `path` -> its summary figure (default: summary.png beside it); returns the PNG's path."""
    try:
        with open(path) as f:
            data = json.load(f)
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file (an eval writes RUN/eval/eval.json)") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not JSON ({err})") from None
    if not isinstance(data, dict) or "evals" not in data:
        raise ValueError(f"{path}: not an eval.json (expected {{\"meta\": ..., \"evals\": [...]}})")
    return summary_figure(data["evals"], out or os.path.join(os.path.dirname(path), "summary.png"))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("eval_json", help="RUN/eval/eval.json")
    p.add_argument("--out", default=None, help="PNG to write (default: summary.png beside eval.json)")
    a = p.parse_args(argv)
    try:
        print("wrote", figure_of_file(a.eval_json, a.out))
    except ValueError as err:
        p.error(str(err))
    return 0


if __name__ == "__main__":
    sys.exit(main())
