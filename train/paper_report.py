"""The tables of `train.paper`: per-cell rates with Wilson intervals, paired comparisons, the paper's numbers next to
ours; written as a section of docs/paper.md, CSV and JSON under docs/data/paper/ and a bar chart under docs/img/.

Inputs are the evaluated cells: `cells[(row key, task)]` = a list with one record per training seed,
{"seed", "stage_names", "reached": [N][n_stages] 0/1 (the sticky flags of each episode)}, every seed on the same N
episodes. A sub-stage counts when it and every earlier one were reached (the paper's convention), so the last
sub-stage is the overall success. Pure bookkeeping: no JAX, no training; the tests run it on fake cells.
"""
from __future__ import annotations

import csv
import json
import os

import numpy as np

from train import attention_mass
from train.paired import paired_difference
from train.paper_tables import FIG3_COMPARISONS, PAPER_NOTES, Table, components
from train.wilson import wilson_interval

ORDER = ("table1", "table2", "table3", "fig3")
SEEDS_KEY = "training seeds of the headline rows"  # the key of a record's meta that lists them
HEADER = ("# The paper's tables in simulation (issue 13)\n\n"
          "Written by `python -m train.paper table1|table2|table3|fig3` (train/paper.py); each command rewrites its own "
          "section and keeps the notes block in it. Raw numbers: docs/data/paper/; figures: docs/img/paper_*.png.\n")


def stage_success(reached) -> np.ndarray:
    """`[N, n_stages]` sticky flags -> `[N, n_stages]` bool: stage j counts when stages 0..j were all reached."""
    return np.cumprod(np.asarray(reached, bool), axis=1).astype(bool)


def _runs(records: list[dict]) -> np.ndarray:
    """`[seeds, N, n_stages]` stage successes of one cell's per-seed records."""
    return np.stack([stage_success(r["reached"]) for r in records])


def common_seeds(ca: list[dict], cb: list[dict]) -> tuple[list[dict], list[dict]]:
    """The records of two cells restricted to the training seeds both have, in the same order. A row trained once
    (seed 0) is compared with seed 0 of a headline row, not repeated against each of its seeds: the pairs are the
    same weights' episodes (or the same seed's models), and the discordant counts are not inflated."""
    by_seed = {r.get("seed"): r for r in cb}
    both = [r for r in ca if r.get("seed") in by_seed]
    return both, [by_seed[r.get("seed")] for r in both]


def rate_summary(success: np.ndarray) -> dict:
    """`[seeds, N]` bool -> rate (mean over seeds and episodes), Wilson 95% of the pooled counts, per-seed rates."""
    k, n = int(success.sum()), int(success.size)
    per_seed = success.mean(1)
    return {"rate": k / n, "ci95": list(wilson_interval(k, n)), "successes": k, "trials": n,
            "seeds": int(success.shape[0]), "seed_rates": per_seed.tolist(),
            "seed_std": float(np.std(per_seed, ddof=1)) if len(per_seed) > 1 else None}


def _stage_names(table: Table, cells: dict, task: str) -> list[str]:
    for row in table.rows:
        if (row.key, task) in cells:
            return list(cells[(row.key, task)][0]["stage_names"])
    import envs_mjx.tasks as tasks_lib
    return list(tasks_lib.get(task).stage_names)


def _scripted_stages(row, task: str) -> int:
    """Sub-stages a row's start gives away (the grasps of `GraspedStart`), shown but not compared."""
    if row.condition.start != "grasped":
        return 0
    import envs_mjx.tasks as tasks_lib
    return int(tasks_lib.get(task).contact_stage or 0)


def _paper_value(table: Table, row, task: str, stage: int | None):
    values = table.paper.get(row.paper, {}) if row.paper else {}
    if task == "avg":
        return values.get("avg")
    v = values.get(task)
    if isinstance(v, list):
        return v[stage if stage is not None else -1]
    return v


def aggregate(table: Table, cells: dict, meta: dict | None = None) -> dict:
    """The table as a JSON-ready record: every row's cells (per task and sub-stage, or overall + average), the paired
    comparisons and the paper's numbers beside ours. Missing cells are `None` (pending)."""
    names = {task: _stage_names(table, cells, task) for task in table.tasks}
    rows = []
    for row in table.rows:
        entry = {"key": row.key, "label": row.label, "model": None if row.model is None else row.model.name,
                 "condition": vars(row.condition) if row.model else None, "paper_row": row.paper, "tasks": {},
                 "components": components(row.model.variant) if row.model and table.name == "table3" else None,
                 "planned_seeds": len(row.seeds((meta or {}).get(SEEDS_KEY, [0])))}
        overall = []
        for task in table.tasks:
            records = cells.get((row.key, task))
            runs = _runs(records) if records else None
            stages = []
            for j, name in enumerate(names[task]):
                s = rate_summary(runs[:, :, j]) if runs is not None else None
                stages.append({"name": name, "ours": s, "paper": _paper_value(table, row, task, j),
                               "scripted": j < _scripted_stages(row, task)})
            entry["tasks"][task] = stages
            overall.append(runs[:, :, -1] if runs is not None else None)
        complete = all(o is not None for o in overall) and len({o.shape[0] for o in overall}) == 1
        entry["avg"] = {"ours": rate_summary(np.concatenate(overall, axis=1)) if complete else None,
                        "paper": _paper_value(table, row, "avg", None)}
        if entry["avg"]["paper"] is None and table.columns == "overall" and row.paper:
            paper = [_paper_value(table, row, t, None) for t in table.tasks]
            entry["avg"]["paper"] = None if None in paper else float(np.mean(paper))
        rows.append(entry)
    return {"table": table.name, "title": table.title, "columns": table.columns, "meta": meta or {},
            "rows": rows, "comparisons": compare(table, cells, names), "paper_note": PAPER_NOTES.get(table.name)}


def compare(table: Table, cells: dict, names: dict) -> list[dict]:
    """Each of the table's comparisons A - B on the same episodes: per task and sub-stage ("stages" tables; the
    sub-stages a grasped start gives away are left out) or per task overall and the average ("overall" tables)."""
    by_key = {r.key: r for r in table.rows}
    out = []
    for a, b in table.comparisons:
        ra, rb = by_key[a], by_key[b]
        pooled_a, pooled_b = [], []
        for task in table.tasks:
            ca, cb = common_seeds(cells.get((a, task)) or [], cells.get((b, task)) or [])
            if not ca:
                continue
            sa, sb = _runs(ca), _runs(cb)
            first = max(_scripted_stages(ra, task), _scripted_stages(rb, task))
            stages = range(first, len(names[task])) if table.columns == "stages" else [len(names[task]) - 1]
            for j in stages:
                d = paired_difference(sa[:, :, j], sb[:, :, j])
                pa, pb = _paper_value(table, ra, task, j), _paper_value(table, rb, task, j)
                out.append({"a": a, "b": b, "task": task, "stage": names[task][j], **d,
                            "paper_diff": None if pa is None or pb is None else pa - pb})
            pooled_a.append(sa[:, :, -1])
            pooled_b.append(sb[:, :, -1])
        if table.columns == "overall" and len(pooled_a) == len(table.tasks):
            if len({x.shape[0] for x in pooled_a}) == 1 and len({x.shape[0] for x in pooled_b}) == 1:
                d = paired_difference(np.concatenate(pooled_a, 1), np.concatenate(pooled_b, 1))
                pa, pb = _paper_value(table, ra, "avg", None), _paper_value(table, rb, "avg", None)
                out.append({"a": a, "b": b, "task": "avg", "stage": "overall", **d,
                            "paper_diff": None if pa is None or pb is None else pa - pb})
    return out


# ---- text ---------------------------------------------------------------------------------------------------

def _fmt(s: dict | None, paper=None, scripted: bool = False, planned: int = 1) -> str:
    ours = "pending" if s is None else f"{s['rate']:.2f} [{s['ci95'][0]:.2f}, {s['ci95'][1]:.2f}]"
    if s is not None and s["seeds"] > 1:
        ours += f" ±{s['seed_std']:.2f}"
    if s is not None and s["seeds"] < planned:
        ours += f" ({s['seeds']} of {planned} seeds)"
    if scripted and s is not None:
        ours = f"({s['rate']:.2f} scripted)"
    return ours + (f" · {paper:.2f}" if paper is not None else " · -")


def _head(cells: list[str]) -> list[str]:
    return ["| " + " | ".join(cells) + " |", "|" + "---|" * len(cells)]


def markdown(record: dict) -> str:
    """The table(s) of `aggregate`'s record, the comparisons and a line on the agreement with the paper."""
    lines = [f"Cells: ours = rate [95% Wilson CI] (± std over training seeds where several) · the paper's number "
             f"(`-`: the paper has none). {record['meta'].get('episodes', '?')} episodes per cell and seed, the "
             "same episodes for every row."]
    rows = [r for r in record["rows"]]
    if record["columns"] == "stages":
        for task in record["rows"][0]["tasks"]:
            names = [s["name"] for s in record["rows"][0]["tasks"][task]]
            lines += ["", f"**{task}**", ""]
            lines += _head(["row"] + [f"{n} ->" for n in names[:-1]] + [f"{names[-1]} (overall)"])
            for r in rows:
                lines.append("| " + " | ".join([r["label"]] + [_fmt(s["ours"], s["paper"], s["scripted"],
                                                                    r["planned_seeds"])
                                                               for s in r["tasks"][task]]) + " |")
    else:
        tasks = list(record["rows"][0]["tasks"])
        extra = ["gate", "ACA", "direct", "dual", "format"] if record["table"] == "table3" else []
        lines += [""] + _head(["row"] + extra + tasks + ["AVG"])
        for r in rows:
            comp = []
            if extra:
                c = r["components"] or {}
                comp = ["x" if c.get(k) else "" for k in ("gate", "adaptive_cross_attention", "direct", "dual_stream")]
                comp.append(str(c.get("format", "")))
            cells = [_fmt(r["tasks"][t][-1]["ours"], r["tasks"][t][-1]["paper"], planned=r["planned_seeds"])
                     for t in tasks]
            lines.append("| " + " | ".join([r["label"]] + comp + cells
                                           + [_fmt(r["avg"]["ours"], r["avg"]["paper"], planned=r["planned_seeds"])])
                         + " |")
    if record.get("paper_note"):
        lines += ["", f"Note on the paper's numbers: {record['paper_note']}"]
    comps = record["comparisons"]
    lines += ["", "Paired comparisons (same episodes): A - B with its paired bootstrap 95% CI (episodes and seeds "
              "resampled), McNemar's exact p on the discordant episodes (pooled over seeds), and the paper's A - B.", ""]
    lines += _head(["A - B", "task", "stage", "ours [95% CI]", "A only / B only", "McNemar p", "paper"])
    for c in comps:
        paper = "-" if c["paper_diff"] is None else f"{c['paper_diff']:+.2f}"
        lines.append(f"| {c['a']} - {c['b']} | {c['task']} | {c['stage']} | {c['diff']:+.2f} "
                     f"[{c['ci95'][0]:+.2f}, {c['ci95'][1]:+.2f}] | {c['a_only']} / {c['b_only']} | "
                     f"{c['p_mcnemar']:.3g} | {paper} |")
    if not comps:
        lines.append("| (no comparison has both rows evaluated yet) | | | | | | |")
    lines += ["", agreement(comps)]
    return "\n".join(lines)


def agreement(comps: list[dict]) -> str:
    """One sentence: how many of the paper's differences have our sign, and how many of ours exclude 0."""
    with_paper = [c for c in comps if c["paper_diff"] is not None and c["paper_diff"] != 0]
    if not comps:
        return "Agreement with the paper: nothing to compare yet."
    same = sum(np.sign(c["diff"]) == np.sign(c["paper_diff"]) for c in with_paper)
    sure = sum(c["ci95"][0] > 0 or c["ci95"][1] < 0 for c in comps)
    return (f"Agreement with the paper (automatic): {same} of {len(with_paper)} differences the paper reports have "
            f"our sign; {sure} of {len(comps)} of our differences exclude 0 at 95%.")


# ---- files --------------------------------------------------------------------------------------------------

CSV_FIELDS = ("table", "row", "label", "task", "stage", "rate", "ci_lo", "ci_hi", "successes", "trials", "seeds",
              "seed_std", "paper")


def csv_rows(record: dict) -> list[dict]:
    out = []
    for r in record["rows"]:
        items = [(t, s["name"], s["ours"], s["paper"]) for t, stages in r["tasks"].items() for s in stages]
        if record["columns"] == "overall":
            items = [(t, stages[-1]["name"], stages[-1]["ours"], stages[-1]["paper"]) for t, stages in r["tasks"].items()]
            items.append(("avg", "overall", r["avg"]["ours"], r["avg"]["paper"]))
        for task, stage, s, paper in items:
            s = s or {}
            out.append({"table": record["table"], "row": r["key"], "label": r["label"], "task": task, "stage": stage,
                        "rate": s.get("rate"), "ci_lo": (s.get("ci95") or [None])[0],
                        "ci_hi": (s.get("ci95") or [None, None])[1], "successes": s.get("successes"),
                        "trials": s.get("trials"), "seeds": s.get("seeds"), "seed_std": s.get("seed_std"),
                        "paper": paper})
    return out


def write_csv(path: str, rows: list[dict], fields) -> None:
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(fields))
        w.writeheader()
        w.writerows(rows)


def upsert_section(path: str, name: str, body: str) -> None:
    """Put `body` as section `name` of the markdown file `path` (sections in `ORDER`, the text before them kept);
    the section's notes block (`<!-- notes:NAME -->` ... `<!-- /notes:NAME -->`) keeps what was written there."""
    text = open(path).read() if os.path.exists(path) else HEADER
    sections, head = {}, text
    for n in ORDER + tuple(_section_names(text)):
        start, end = f"<!-- paper:{n} -->", f"<!-- /paper:{n} -->"
        if start in head and end in head:
            before, rest = head.split(start, 1)
            inner, after = rest.split(end, 1)
            sections[n] = inner
            head = before + after
    old = sections.get(name, "")
    n0, n1 = f"<!-- notes:{name} -->", f"<!-- /notes:{name} -->"
    if n0 in old and n1 in old and n0 in body and n1 in body:
        kept = old.split(n0, 1)[1].split(n1, 1)[0]
        body = body.split(n0, 1)[0] + n0 + kept + n1 + body.split(n1, 1)[1]
    sections[name] = "\n" + body.strip("\n") + "\n"
    names = [n for n in ORDER if n in sections] + [n for n in sections if n not in ORDER]
    out = head.rstrip("\n") + "\n\n" + "\n\n".join(f"<!-- paper:{n} -->{sections[n]}<!-- /paper:{n} -->" for n in names)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "w") as f:
        f.write(out + "\n")


def _section_names(text: str) -> list[str]:
    return [part.split(" -->", 1)[0] for part in text.split("<!-- paper:")[1:]]


def notes_block(name: str) -> str:
    return (f"<!-- notes:{name} -->\n_Where we agree with the paper, where we don't, and why: to write from the numbers "
            f"above (this block is kept when the section is rewritten)._\n<!-- /notes:{name} -->")


def section(record: dict, command: str, figure: str | None) -> str:
    meta = record["meta"]
    lines = [f"## {record['title']}", "", f"`{command}`", ""]
    setup = [f"{k} {v}" for k, v in meta.items() if k != "episodes"]
    if setup:
        lines += ["Setup: " + "; ".join(setup) + ".", ""]
    lines.append(markdown(record))
    if figure:
        lines += ["", f"![{record['table']}]({figure})"]
    lines += ["", notes_block(record["table"])]
    return "\n".join(lines)


def write_table(record: dict, doc: str, data_dir: str, img_dir: str, command: str) -> dict:
    """Write `record` (`aggregate`) to the doc section, `data_dir/<table>.{json,csv}` and `img_dir/paper_<table>.png`;
    returns the paths."""
    name = record["table"]
    os.makedirs(data_dir, exist_ok=True)
    js, cs, png = (os.path.join(data_dir, f"{name}.json"), os.path.join(data_dir, f"{name}.csv"),
                   os.path.join(img_dir, f"paper_{name}.png"))
    with open(js, "w") as f:
        json.dump(record, f, indent=1)
    write_csv(cs, csv_rows(record), CSV_FIELDS)
    drawn = bar_chart(record, png)
    upsert_section(doc, name, section(record, command, os.path.relpath(png, os.path.dirname(doc)) if drawn else None))
    return {"doc": doc, "json": js, "csv": cs, "figure": png if drawn else None}


# ---- figures ------------------------------------------------------------------------------------------------

def _panels(record: dict) -> list[tuple[str, list[str], list[tuple[str, list]]]]:
    """[(panel title, x labels, [(series label, [(ours summary or None, paper value) per x])])]."""
    rows = [r for r in record["rows"] if r["model"] is not None]
    if record["columns"] == "stages":
        return [(task, [s["name"] for s in rows[0]["tasks"][task]],
                 [(r["key"], [(None if s["scripted"] else s["ours"], s["paper"]) for s in r["tasks"][task]])
                  for r in rows]) for task in rows[0]["tasks"]]
    tasks = list(rows[0]["tasks"])
    return [("overall success", tasks + ["AVG"],
             [(r["key"], [(r["tasks"][t][-1]["ours"], r["tasks"][t][-1]["paper"]) for t in tasks]
               + [(r["avg"]["ours"], r["avg"]["paper"])]) for r in rows])]


def bar_chart(record: dict, out: str) -> bool:
    """Bars of our rates with their Wilson 95% intervals, the paper's numbers as black ticks; False if nothing to draw."""
    panels = _panels(record)
    if not any(s is not None for _, _, series in panels for _, cells in series for s, _ in cells):
        return False
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n_series, cols = len(panels[0][2]), min(2, len(panels))  # Table 1 as the paper lays it out: 2 x 2 tasks
    rows = -(-len(panels) // cols)
    width = max(len(labels) for _, labels, _ in panels) * (0.4 + 0.18 * n_series)
    fig, axes = plt.subplots(rows, cols, squeeze=False, figsize=(min(16.0, max(6.0, cols * width)), 3.0 * rows + 0.8))
    colours = plt.get_cmap("tab10" if n_series <= 10 else "tab20").colors  # one colour per series (Table 3 has 11)
    step = 0.8 / n_series
    for ax, (title, labels, series) in zip(axes.ravel(), panels):
        for k, (label, cells) in enumerate(series):
            xs = np.arange(len(labels)) - 0.4 + step * (k + 0.5)
            for x, (s, paper) in zip(xs, cells):
                if s is not None:
                    lo, hi = s["ci95"]
                    ax.bar(x, s["rate"], step * 0.9, color=colours[k % len(colours)], label=label if x == xs[0] else None)
                    ax.plot([x, x], [lo, hi], color="k", lw=0.8)
                if paper is not None:
                    ax.plot([x - step * 0.4, x + step * 0.4], [paper, paper], color="k", lw=2.0)
        ax.set_xticks(np.arange(len(labels)), labels, fontsize=7, rotation=20)
        ax.set_ylim(0, 1.05)
        ax.set_title(title, fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    for ax in axes.ravel()[len(panels):]:
        ax.set_visible(False)
    axes[0][0].set_ylabel("success (bars: ours, 95% Wilson CI;\nblack ticks: the paper)", fontsize=8)
    handles = [plt.Rectangle((0, 0), 1, 1, color=colours[k % len(colours)]) for k in range(n_series)]
    fig.legend(handles, [label for label, _ in panels[0][2]], loc="lower center", ncol=min(n_series, 4), fontsize=7,
               frameon=False)
    fig.suptitle(record["title"], fontsize=9)
    fig.tight_layout(rect=(0, (0.08 + 0.03 * (n_series // 4)) / rows, 1, 1))
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return True


# ---- Fig. 3 -------------------------------------------------------------------------------------------------

SETS = ("target", "head", "left_wrist", "right_wrist", "text")


def fig3_aggregate(results: dict, meta: dict | None = None) -> dict:
    """`results[(model variant, task)]` = `attention_mass.measure` output -> pooled over tasks (episodes of each task
    are the clusters): {(model, query): {phase: {set: mean, ci95, chance, frames}}}, per task, and the comparisons."""
    pooled, per_task = {}, []
    frames = {}
    for (model, task), m in results.items():
        f = m["per_frame"]
        clusters = np.array([f"{task}/{e}" for e in f["episode"]])
        for query, shares in f["share"].items():
            for phase in attention_mass.PHASES:
                sel = np.asarray(f[phase], bool)
                for name in SETS:
                    frames.setdefault((model, query, phase, name), []).append(
                        (np.asarray(shares[name])[sel], clusters[sel], np.asarray(f["chance"][name])[sel]))
                    s = m["queries"][query][phase][name]
                    per_task.append({"model": model, "query": query, "task": task, "phase": phase, "set": name, **s})
    for (model, query, phase, name), parts in frames.items():
        x = np.concatenate([p[0] for p in parts])
        mean, ci = attention_mass.cluster_mean_ci(x, np.concatenate([p[1] for p in parts]))
        chance = np.concatenate([p[2] for p in parts])
        pooled.setdefault(f"{model}/{query}", {}).setdefault(phase, {})[name] = {
            "mean": mean, "ci95": ci, "chance": float(chance.mean()) if chance.size else float("nan"),
            "frames": int(x.size)}
    comps = []
    for (ma, qa), (mb, qb) in FIG3_COMPARISONS:
        for phase in attention_mass.PHASES:
            diffs, clusters = [], []
            for (model, task), m in results.items():
                other = results.get((mb, task))
                if model != ma or other is None or qa not in m["per_frame"]["share"] or \
                        qb not in other["per_frame"]["share"]:
                    continue
                sel = np.asarray(m["per_frame"][phase], bool)
                a = np.asarray(m["per_frame"]["share"][qa]["target"])[sel]
                b = np.asarray(other["per_frame"]["share"][qb]["target"])[sel]
                diffs.append(a - b)
                clusters.append(np.array([f"{task}/{e}" for e in np.asarray(m["per_frame"]["episode"])[sel]]))
            if diffs:
                mean, ci = attention_mass.cluster_mean_ci(np.concatenate(diffs), np.concatenate(clusters))
                comps.append({"a": f"{ma}/{qa}", "b": f"{mb}/{qb}", "phase": phase, "set": "target", "diff": mean,
                              "ci95": ci})
    return {"table": "fig3", "title": "Fig. 3: where the action expert looks, before vs during contact",
            "meta": meta or {}, "pooled": pooled, "per_task": per_task, "comparisons": comps}


def fig3_markdown(record: dict) -> str:
    lines = ["Share of the condition token's cross-attention mass (mean over layers, heads and Euler steps) on the "
             "target object's image tokens, on each camera and on the text, pooled over the tasks' frames (mean [95% "
             "CI, episodes resampled]; chance: the share of uniform attention).", ""]
    lines += _head(["model / query", "phase"] + [f"{s}" for s in SETS] + ["target chance"])
    for key, by_phase in record["pooled"].items():
        for phase, sets in by_phase.items():
            cells = [f"{sets[s]['mean']:.3f} [{sets[s]['ci95'][0]:.3f}, {sets[s]['ci95'][1]:.3f}]" for s in SETS]
            lines.append(f"| {key} | {phase} ({sets['target']['frames']} frames) | " + " | ".join(cells)
                         + f" | {sets['target']['chance']:.3f} |")
    lines += ["", "Paired on the same frames (target share, A - B):", ""]
    lines += _head(["A - B", "phase", "diff [95% CI]"])
    for c in record["comparisons"]:
        lines.append(f"| {c['a']} - {c['b']} | {c['phase']} | {c['diff']:+.3f} [{c['ci95'][0]:+.3f}, "
                     f"{c['ci95'][1]:+.3f}] |")
    lines += ["", "The paper's Fig. 3 shows attention maps only (no numbers): direct tactile incorporation (Ex1) moves "
              "the action expert's attention away from the target object; the measured counterpart is the first row "
              "of the paired table."]
    return "\n".join(lines)


def write_fig3(record: dict, results: dict, doc: str, data_dir: str, img_dir: str, command: str) -> dict:
    """Fig. 3's section, `fig3.{json,csv}` and the figures `paper_fig3.png` (heat maps of one task's example frames)
    and `paper_fig3_bars.png` (target share with CIs)."""
    os.makedirs(data_dir, exist_ok=True)
    js, cs = os.path.join(data_dir, "fig3.json"), os.path.join(data_dir, "fig3.csv")
    with open(js, "w") as f:
        json.dump(record, f, indent=1)
    write_csv(cs, [{k: (v if not isinstance(v, list) else json.dumps(v)) for k, v in r.items()}
                   for r in record["per_task"]], ("model", "query", "task", "phase", "set", "mean", "ci95", "chance",
                                                  "frames"))
    heat, bars = os.path.join(img_dir, "paper_fig3.png"), os.path.join(img_dir, "paper_fig3_bars.png")
    drew = fig3_figures(record, results, heat, bars)
    lines = [f"## {record['title']}", "", f"`{command}`", ""]
    if record["meta"]:
        lines += ["Setup: " + "; ".join(f"{k} {v}" for k, v in record["meta"].items()) + ".", ""]
    lines.append(fig3_markdown(record))
    if drew:
        rel = lambda p: os.path.relpath(p, os.path.dirname(doc))  # noqa: E731
        lines += ["", f"![fig3 heat maps]({rel(heat)})", "", f"![fig3 target share]({rel(bars)})"]
    lines += ["", notes_block("fig3")]
    upsert_section(doc, "fig3", "\n".join(lines))
    return {"doc": doc, "json": js, "csv": cs, "figures": [heat, bars] if drew else []}


def fig3_figures(record: dict, results: dict, heat_png: str, bars_png: str) -> bool:
    """The heat maps over one task's example frames (rows: model/query, columns: camera x phase) and the bars."""
    if not results:
        return False
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    task = sorted({t for _, t in results})[0]
    rows = [(model, query, m) for (model, t), m in sorted(results.items()) if t == task for query in m["queries"]]
    phases = [p for p in attention_mass.PHASES if p in rows[0][2]["examples"]]
    n_cam = len(rows[0][2]["examples"][phases[0]]["images"])
    fig, axes = plt.subplots(len(rows), n_cam * len(phases), squeeze=False,
                             figsize=(1.5 * n_cam * len(phases), 1.5 * len(rows) + 0.6))
    for i, (model, query, m) in enumerate(rows):
        for j, phase in enumerate(phases):
            ex = m["examples"][phase]
            for c in range(n_cam):
                ax = axes[i][j * n_cam + c]
                image = np.asarray(ex["images"][c], np.uint8)
                h = np.asarray(ex["heat"][query][c])
                ax.imshow(image, extent=(0, 1, 1, 0))
                ax.imshow(h / max(h.max(), 1e-9), cmap="magma", alpha=0.55, extent=(0, 1, 1, 0), vmin=0, vmax=1)
                ys, xs = np.nonzero(np.asarray(ex["target"][c]))
                g = h.shape[0]
                for y, x in zip(ys, xs):
                    ax.add_patch(plt.Rectangle((x / g, y / g), 1 / g, 1 / g, fill=False, ec="cyan", lw=0.8))
                ax.set_xticks([])
                ax.set_yticks([])
                if i == 0:
                    cams = m.get("cameras") or [f"cam {k}" for k in range(n_cam)]
                    ax.set_title(f"{phase}: {cams[c]}", fontsize=7)
            axes[i][0].set_ylabel(f"{model}/{query}", fontsize=7)
    fig.suptitle(f"{task}: condition-token attention (magma), target tokens (cyan)", fontsize=8)
    fig.tight_layout()
    os.makedirs(os.path.dirname(heat_png) or ".", exist_ok=True)
    fig.savefig(heat_png, dpi=110)
    plt.close(fig)

    keys = list(record["pooled"])
    fig, ax = plt.subplots(figsize=(max(4.0, 1.0 * len(keys) + 1), 3.2))
    for k, key in enumerate(keys):
        for j, phase in enumerate(attention_mass.PHASES):
            s = record["pooled"][key].get(phase, {}).get("target")
            if s is None or not np.isfinite(s["mean"]):
                continue
            x = k + (j - 0.5) * 0.38
            ax.bar(x, s["mean"], 0.36, color=("tab:blue", "tab:orange")[j], label=phase if k == 0 else None)
            ax.plot([x, x], s["ci95"], color="k", lw=0.8)
            ax.plot([x - 0.18, x + 0.18], [s["chance"]] * 2, color="k", ls=":", lw=1.0)
    ax.set_xticks(np.arange(len(keys)), keys, fontsize=7, rotation=20)
    ax.set_ylabel("target share (dotted: chance)", fontsize=8)
    ax.legend(fontsize=7, frameon=False)
    fig.tight_layout()
    fig.savefig(bars_png, dpi=110)
    plt.close(fig)
    return True
