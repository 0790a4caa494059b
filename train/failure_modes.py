"""Where a policy's stages fail, measured in closed loop on the eval's episodes: the first (grasp) stage (it went
to another object, reached the right one and did not hold it, or reached none), pick_place's place stage
(`classify_place`) and stamp's press (`classify_press`).

For each episode the rollout records, every control step, the midpoint of the right gripper's two pads and the
centres of the task's candidate objects (`CANDIDATES`: pick_place's cube, ball and bar; open_drawer's two
handles; stamp's one handle), and which one the instruction names (`state.params["target"]`). An episode that
misses the first stage is then

  - `wrong_object`: the pads came within `reach_m` of another candidate and never of the named one;
  - `reached_not_held`: the pads came within `reach_m` of the named object, but it was never grasped;
  - `reached_none`: neither.

(`wrong_object` needs a task with distractors: stamp has one handle.) Each class also gets the closest approach to
the named object (min over steps of the pad-midpoint distance) and its horizontal / vertical parts: a policy that
aims at the wrong spot and one that does not descend fail differently.

For stamp the rollout also records each ink pad's force on the stamp face and how far the stamp is off the target
pad's centre, and the grasped episodes that miss the stamp stage are classified by what the press lacked
(`classify_press`): a contact stage that touch should decide fails differently when the stamp never reaches the
pad, when it lands off centre, and when the force is wrong.

    python -m train.failure_modes --model checkpoints/vanilla_sim_small --tasks pick_place open_drawer stamp \
        --episodes 200 --json docs/data/learn/failure_modes.json

Same episodes as `python -m train.main eval --eval-tasks T --episodes N --eval-seed S`.
"""
from __future__ import annotations

import argparse
import json
import os

import jax.numpy as jnp
import numpy as np

from envs_mjx import tactile
from envs_mjx.tasks import pick_place, stamp
from train.main import DEFAULT_HELD  # train.main eval's held budget (a constant: no JAX is imported for it)

# task -> (kind, names): candidate objects the named target is one of ("body": body origins, "geom": geom centres)
CANDIDATES = {
    "pick_place": ("body", ("cube", "ball", "bar")),
    "open_drawer": ("geom", ("handle0", "handle1")),
    "stamp": ("geom", ("stamp_handle",)),  # the pads close on the handle
}
# tasks with a place stage after the grasp: the named plate's centre is recorded, and the grasped episodes that
# miss the place stage are classified too (`classify_place`)
PLACE_TASKS = {"pick_place": {"plate_half": pick_place.PLATE_HALF, "rest_z": tuple(pick_place.REST_Z.tolist())}}
RIGHT_PADS = (2, 3)  # indices into `Handles.pad_geoms` (left a, left b, right a, right b)


def make_probe(env, task: str):
    """probe(state) -> {"pads": [3] right pad midpoint, "cands": [K, 3], "target": int32}: what one control step
    records for the classification; for tasks whose candidates are geoms also "touch": the larger of the two right
    pads' contact force norms (N) on the named geom."""
    if task not in CANDIDATES:
        raise ValueError(f"failure_modes: no candidate objects for task {task!r}; known: {sorted(CANDIDATES)}")
    kind, names = CANDIDATES[task]
    h = env.h
    ids = jnp.array([h.body(n) if kind == "body" else h.geom(n) for n in names])
    pads = jnp.array([h.pad_geoms[i] for i in RIGHT_PADS])

    def probe(state):
        d = state.data
        cands = (d.xpos if kind == "body" else d.geom_xpos)[ids]
        target = state.params["target"] if len(names) > 1 else jnp.zeros((), jnp.int32)
        out = {"pads": d.geom_xpos[pads].mean(0), "cands": cands, "target": jnp.asarray(target, jnp.int32)}
        if task in PLACE_TASKS:
            out["plate"] = state.params["plate_xy"][state.params["plate"]]
        if task == "stamp":  # the press: every ink pad's force on the face, and the stamp's offset from the target's
            out["squares"] = stamp.square_forces(h, env.mx, d)
            out["square"] = jnp.asarray(state.params["target"], jnp.int32)
            out["off_centre"] = stamp.off_centre(h, d, state.params)
        if kind == "geom":
            named = ids[target][None]
            out["touch"] = jnp.max(jnp.stack([jnp.linalg.norm(tactile.pair_force(env.mx, d, pad[None], named))
                                              for pad in pads]))
        return out
    return probe


def median_mm(x: np.ndarray, mask: np.ndarray) -> float | None:
    """The median of `x[mask]` (metres) in mm, None where the mask is empty."""
    return float(np.median(x[mask]) * 1e3) if mask.any() else None


def classify(first_stage: np.ndarray, pads: np.ndarray, cands: np.ndarray, target: np.ndarray,
             reach_m: float = 0.02, touch: np.ndarray | None = None) -> dict:
    """Failure classes of the episodes that miss the first stage.

    first_stage [N] bool; pads [N, T, 3]; cands [N, T, K, 3]; target [N] (the named candidate). Returns the count
    and share of each class (`success` and the three failures), and per class the medians of the closest approach
    to the named object (mm) and of its horizontal and vertical parts at that step (`xy_mm`, `dz_mm`: pads above the
    object > 0; `dx_mm`, `dy_mm`: the signed world-frame parts of the horizontal one, so a miss that always falls on
    one side shows as a median far from 0), and when it came (`t_closest_median`, a fraction of the episode: near 1,
    the episode ran out). Steps whose record is not finite (the physics diverged) are skipped; `non_finite` counts the
    episodes with any. `touch` [N, T] (N, optional): a right pad's contact force on the named object; each class then
    also gets `touched_share`, the share of its episodes in which a pad touched it (> `tactile.CONTACT_THRESHOLD`)."""
    first_stage = np.asarray(first_stage, bool)
    n, t, k = cands.shape[:3]
    delta = pads[:, :, None, :] - cands  # [N, T, K, 3]
    dist = np.linalg.norm(delta, axis=-1)
    finite = np.isfinite(dist)
    dist = np.where(finite, dist, np.inf)
    closest = dist.min(1)  # [N, K] closest approach to each candidate
    rows = np.arange(n)
    to_target = closest[rows, target]
    others = np.where(np.arange(k)[None, :] == target[:, None], np.inf, closest).min(1)
    t_star = dist[rows, :, target].argmin(1)
    at = delta[rows, t_star, target]  # [N, 3] pads minus object at the closest step
    xy, dz = np.linalg.norm(at[:, :2], axis=-1), at[:, 2]
    reached_target, reached_other = to_target < reach_m, others < reach_m
    classes = {
        "success": first_stage,
        "wrong_object": ~first_stage & ~reached_target & reached_other,
        "reached_not_held": ~first_stage & reached_target,
        "reached_none": ~first_stage & ~reached_target & ~reached_other,
    }
    touched = None if touch is None else (np.nan_to_num(np.asarray(touch)) > tactile.CONTACT_THRESHOLD).any(1)
    out = {"episodes": n, "reach_m": reach_m, "non_finite": int((~finite.all((1, 2))).sum())}
    for name, mask in classes.items():
        ok = mask & np.isfinite(to_target)
        out[name] = {"count": int(mask.sum()), "share": float(mask.mean()) if n else 0.0,
                     "closest_to_target_mm_median": median_mm(to_target, ok), "xy_mm_median": median_mm(xy, ok),
                     "dz_mm_median": median_mm(dz, ok), "dx_mm_median": median_mm(at[:, 0], ok),
                     "dy_mm_median": median_mm(at[:, 1], ok),
                     "t_closest_median": float(np.median(t_star[ok] / max(t - 1, 1))) if ok.any() else None}
        if touched is not None:
            out[name]["touched_share"] = float(touched[mask].mean()) if mask.any() else None
    if k > 1:
        out["reached_none"].update(miss_towards_other(at, cands[rows, t_star], target,
                                                      classes["reached_none"] & np.isfinite(to_target)))
    return out


def miss_towards_other(at: np.ndarray, cands_at: np.ndarray, target: np.ndarray, mask: np.ndarray) -> dict:
    """Whether misses fall towards another candidate, as a policy that blends two objects' positions would.

    at [N, 3]: pads minus the named object at the closest step; cands_at [N, K, 3]: every candidate then. For
    each episode in `mask`, u = the nearest other candidate minus the named one (xy) and the miss m = at's xy:
    `towards_other_share`, the share of misses within 45 degrees of u (a quarter if the misses are isotropic);
    `towards_other_cos_median`, the median of cos(m, u); `between_s_median`, the median of m . u / |u|^2 (0: on
    the named object, 1: on the other one, 0.5 half-way) and `other_distance_mm_median`, the median |u|."""
    n, k = cands_at.shape[:2]
    rows = np.arange(n)
    u_all = cands_at[:, :, :2] - cands_at[rows, target][:, None, :2]  # [N, K, 2]
    d_all = np.where(np.arange(k)[None, :] == target[:, None], np.inf, np.linalg.norm(u_all, axis=-1))
    u = u_all[rows, d_all.argmin(1)]
    m = at[:, :2]
    dot = (m * u).sum(-1)
    cos = dot / np.maximum(np.linalg.norm(m, axis=-1) * np.linalg.norm(u, axis=-1), 1e-12)
    ok = mask & np.isfinite(cos)
    if not ok.any():
        return {"towards_other_share": None, "towards_other_cos_median": None, "between_s_median": None,
                "other_distance_mm_median": None}
    return {"towards_other_share": float((cos[ok] > np.cos(np.pi / 4)).mean()),
            "towards_other_cos_median": float(np.median(cos[ok])),
            "between_s_median": float(np.median(dot[ok] / np.maximum((u[ok] ** 2).sum(-1), 1e-12))),
            "other_distance_mm_median": median_mm(np.linalg.norm(u, axis=-1), ok)}


def classify_place(grasped: np.ndarray, placed: np.ndarray, cands: np.ndarray, target: np.ndarray,
                   plate: np.ndarray, plate_half: float, rest_z, lifted_m: float = 0.01) -> dict:
    """Where the grasped episodes that miss the place stage end: the named object's last finite position against
    the named plate.

    grasped, placed [N] bool; cands [N, T, K, 3]; target [N]; plate [N, 2] (the named plate's centre); `rest_z`
    [K] each candidate's resting centre height. Classes of `grasped & ~placed`: `still_up` (the object ends more
    than `lifted_m` above its rest height: carried or stuck in the pads when the episode ran out),
    `down_off_plate` (down, outside the plate's square: dropped or set down in the wrong place) and
    `down_on_plate` (down inside it, so not released: the pads still press). Each with the median distance of
    the object's centre from the plate's edge square (mm, 0 inside) and from its centre."""
    grasped, placed = np.asarray(grasped, bool), np.asarray(placed, bool)
    n = cands.shape[0]
    rows = np.arange(n)
    obj = cands[rows, :, target]  # [N, T, 3]
    finite = np.isfinite(obj).all(-1)
    last = np.where(finite.any(1), finite.shape[1] - 1 - finite[:, ::-1].argmax(1), 0)
    end = obj[rows, last]  # [N, 3] last finite position
    off = np.abs(end[:, :2] - plate) - plate_half  # > 0 outside along that axis
    edge = np.linalg.norm(np.maximum(off, 0.0), axis=-1)
    centre = np.linalg.norm(end[:, :2] - plate, axis=-1)
    up = end[:, 2] > np.asarray(rest_z)[target] + lifted_m
    miss = grasped & ~placed
    classes = {"placed": grasped & placed, "still_up": miss & up, "down_off_plate": miss & ~up & (edge > 0),
               "down_on_plate": miss & ~up & (edge == 0)}
    return {name: {"count": int(m.sum()), "edge_mm_median": median_mm(edge, m),
                   "centre_mm_median": median_mm(centre, m)} for name, m in classes.items()}


def _longest_run(x: np.ndarray) -> np.ndarray:
    """[N, T] bool -> [N] the longest run of consecutive True steps."""
    best = np.zeros(x.shape[0], int)
    run = np.zeros(x.shape[0], int)
    for t in range(x.shape[1]):
        run = np.where(x[:, t], run + 1, 0)
        best = np.maximum(best, run)
    return best


def classify_press(grasped: np.ndarray, stamped: np.ndarray, squares: np.ndarray, target: np.ndarray,
                   off_centre: np.ndarray, contact_n: float = 1.0) -> dict:
    """What stamp's press lacked in the grasped episodes that miss the stamp stage.

    grasped, stamped [N] bool; squares [N, T, 3] each ink pad's force on the stamp face (N); target [N] the named
    pad; off_centre [N, T] (m, `stamp.off_centre`). The stage asks for the target pad's force in [F_LO, F_HI] for
    DWELL consecutive steps with the stamp centred, and the force never above F_MAX. Classes of `grasped &
    ~stamped`, the first that applies: `touched_none` (no pad ever pressed above `contact_n`), `touched_other_only`
    (a distractor pad, never the target), `overshoot` (the target's force went above F_MAX), `off_centre` (the
    target pressed, never while centred), `under_band` (centred, never up to F_LO), `short_dwell` (in the band,
    centred, for fewer than DWELL steps in a row), `other` (none of these: should stay 0). Each with the medians of
    the largest centred target force (N), the longest in-band run (steps) and the smallest offset while the target
    was pressed (mm)."""
    grasped, stamped = np.asarray(grasped, bool), np.asarray(stamped, bool)
    squares = np.nan_to_num(np.asarray(squares, float))
    n = squares.shape[0]
    own = squares[np.arange(n), :, target]  # [N, T] the target pad's force
    others = np.where(np.arange(3)[None, None, :] == target[:, None, None], 0.0, squares).max(-1)
    off = np.nan_to_num(np.asarray(off_centre, float), nan=np.inf)
    centred = off < stamp.CENTRED
    pressed = own > contact_n
    centred_max = np.where(centred, own, 0.0).max(1)
    band_run = _longest_run(centred & (own >= stamp.F_LO) & (own <= stamp.F_HI))
    min_off = np.where(pressed, off, np.inf).min(1)
    miss = grasped & ~stamped
    left = miss.copy()
    classes = {"stamped": grasped & stamped}
    for name, cond in (("touched_none", ~pressed.any(1) & (others <= contact_n).all(1)),
                       ("touched_other_only", ~pressed.any(1)),
                       ("overshoot", own.max(1) > stamp.F_MAX),
                       ("off_centre", ~(pressed & centred).any(1)),
                       ("under_band", centred_max < stamp.F_LO),
                       ("short_dwell", band_run < stamp.DWELL),
                       ("other", np.ones(n, bool))):
        classes[name] = left & cond
        left &= ~cond
    out = {}
    for name, m in classes.items():
        ok = m & np.isfinite(min_off)
        out[name] = {"count": int(m.sum()),
                     "centred_force_max_median": float(np.median(centred_max[m])) if m.any() else None,
                     "band_run_median": float(np.median(band_run[m])) if m.any() else None,
                     "off_centre_mm_median": float(np.median(min_off[ok]) * 1e3) if ok.any() else None}
    return out


def failure_modes(model: str, tasks, episodes: int = 200, batch: int = 100, seed: int = 1000,
                  exec_steps: int = 16, reach_m: float = 0.02, exec_steps_held: int | None = DEFAULT_HELD) -> dict:
    """{task: classify(...)} for the checkpoint at `model` on the `episodes` eval episodes of each task (those of
    `train.main eval`, `train.evaluate.task_salt`), touch as sensed; the chunk schedule is `train.main eval`'s
    (`exec_steps` while both grippers are free, `exec_steps_held` while one holds; None = always `exec_steps`)."""
    import envs_mjx
    from train.evaluate import EvalConfig, make_rollout, run_episodes, task_salt
    from train.trainer import load_policy

    lp = load_policy(model)
    ecfg = EvalConfig(episodes=episodes, batch=min(batch, episodes), exec_steps=exec_steps, seed=seed,
                      exec_steps_held=exec_steps_held)
    out = {"model": model, "step": lp.meta["step"], "sha256": lp.meta["sha256"], "eval_seed": seed,
           "exec_steps": exec_steps, "exec_steps_held": exec_steps_held, "tasks": {}}
    for task in tasks:
        env = envs_mjx.make(task, image_size=lp.cfg.image_size)
        rollout = make_rollout(env, lp.cfg, ecfg, lp.stats, compute=lp.compute, probe=make_probe(env, task))
        reached, _, rec = run_episodes(rollout, lp.params, task_salt(task), ecfg, keep=1.0)
        row = classify(reached[:, 0], rec["pads"], rec["cands"], rec["target"][:, 0], reach_m=reach_m,
                       touch=rec.get("touch"))
        print(f"[failure_modes] {task}: " + ", ".join(
            f"{c} {v['count']}" for c, v in row.items() if isinstance(v, dict)), flush=True)
        if task in PLACE_TASKS:
            row["after_grasp"] = classify_place(reached[:, 0], reached[:, 1], rec["cands"], rec["target"][:, 0],
                                                rec["plate"][:, 0], **PLACE_TASKS[task])
        elif task == "stamp":
            row["after_grasp"] = classify_press(reached[:, 0], reached[:, 1], rec["squares"], rec["square"][:, 0],
                                                rec["off_centre"])
        if "after_grasp" in row:
            print(f"[failure_modes] {task} after the grasp: " + ", ".join(
                f"{c} {v['count']}" for c, v in row["after_grasp"].items()), flush=True)
        out["tasks"][task] = row
    return out


def add_episode_args(p: argparse.ArgumentParser):
    """The closed-loop flags this module and `train.handover` share: which eval episodes, and the chunk schedule."""
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--batch", type=int, default=100)
    p.add_argument("--seed", type=int, default=1000, help="eval seed (as train.main eval --eval-seed)")
    p.add_argument("--exec-steps", type=int, default=16, help="as train.main eval's (default 16)")
    p.add_argument("--exec-steps-held", type=int, default=None,
                   help="as train.main eval's: default 1 when --exec-steps is larger, 0 = off")


def write_json(path: str | None, out: dict):
    """`out` as JSON at `path` (its folder made), when a path is given."""
    if path:
        os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
        with open(path, "w") as f:
            json.dump(out, f, indent=1)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", required=True)
    p.add_argument("--tasks", nargs="+", default=list(CANDIDATES))
    add_episode_args(p)
    p.add_argument("--reach-mm", type=float, default=20.0)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    unknown = [t for t in a.tasks if t not in CANDIDATES]
    if unknown:
        p.error(f"--tasks {unknown}: no candidate objects defined; known: {sorted(CANDIDATES)}")
    if a.episodes < 1 or a.batch < 1 or a.reach_mm <= 0 or a.exec_steps < 1 or (a.exec_steps_held or 0) < 0:
        p.error("--episodes, --batch and --exec-steps must be >= 1, --exec-steps-held >= 0 and --reach-mm > 0")
    from train.main import held_budget
    out = failure_modes(a.model, a.tasks, a.episodes, a.batch, a.seed, a.exec_steps, a.reach_mm / 1e3,
                        held_budget(a.exec_steps, a.exec_steps_held, None))
    write_json(a.json, out)


if __name__ == "__main__":
    main()
