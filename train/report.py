"""The sub-stage table: markdown for stdout and the run folder, JSON for machines."""
from __future__ import annotations

import json
import os


def _cell(stage: dict) -> str:
    lo, hi = stage["ci95"]
    return f"{stage['rate']:.2f} [{lo:.2f}, {hi:.2f}]"


def markdown_table(evals: list[dict]) -> str:
    """`evals`: [{"label", "variant", "tasks": {task: {mode: summary}}}] -> one markdown table per task.

    Each cell is the sub-stage success rate with its 95% Wilson interval; a stage counts only when
    all earlier stages were reached (the paper's Table 1 convention), so the last column is overall.
    """
    tasks = []
    for e in evals:
        tasks += [t for t in e["tasks"] if t not in tasks]
    lines = []
    for task in tasks:
        rows = [(e, mode, s) for e in evals for mode, s in e["tasks"].get(task, {}).items()]
        if not rows:
            continue
        names = [st["name"] for st in rows[0][2]["stages"]]
        n = rows[0][2]["stages"][0]["episodes"]
        lines += [f"### {task} ({n} episodes per row; rate [95% Wilson CI])", "",
                  "| model | touch | " + " | ".join(f"{s} ->" if i < len(names) - 1 else s for i, s in enumerate(names))
                  + " | gate on | gate = contact | contact |",
                  "|---|---|" + "---|" * len(names) + "---|---|---|"]
        for e, mode, s in rows:
            lines.append(f"| {e['label']} | {mode} | " + " | ".join(_cell(st) for st in s["stages"])
                         + f" | {s.get('gate_on', 0):.2f} | {s.get('gate_agrees', 0):.2f} | {s.get('contact', 0):.2f} |")
        lines.append("")
    return "\n".join(lines)


def write_results(folder: str, evals: list[dict], meta: dict | None = None) -> tuple[str, str]:
    """Write `eval.json` and `eval.md` into `folder`; returns their paths."""
    os.makedirs(folder, exist_ok=True)
    js, md = os.path.join(folder, "eval.json"), os.path.join(folder, "eval.md")
    with open(js, "w") as f:
        json.dump({"meta": meta or {}, "evals": evals}, f, indent=1)
    with open(md, "w") as f:
        f.write("# Closed-loop evaluation\n\n")
        if meta:
            f.write("".join(f"- {k}: {v}\n" for k, v in meta.items()) + "\n")
        f.write(markdown_table(evals))
    return js, md
