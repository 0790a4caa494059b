"""Where a closed-loop miss is decided: the scripted oracle drives the reach until the right gripper's pads are
within a distance of the named object, then the policy takes over from that state.

A policy that misses from the reset but grasps when handed over a few cm from the object has its fault early in
the reach (a wrong heading it does not correct, on states of its own); one that misses even from there lacks the
last few cm (close-range precision). The rows are the same episodes (`train.main eval`'s reset and policy keys),
so they pair, and each row's handover is the same oracle trajectory cut at another point:

  - `reset`: no handover (the eval as `train.main eval` runs it);
  - `d=D cm`: `HandoverStart(env, task, D)`: `reset` runs the scripted controller until the pads' midpoint is
    within D of the named object's centre (`failure_modes.make_probe`), or the first sub-stage is done, or the
    task's horizon has passed; the policy then gets the task's whole horizon (`contact_phase.scripted_until`);
  - `k=K`: the same, by the oracle's first K control steps (`--after-steps`);
  - `oracle`: the scripted controller alone, whole episodes, from the same resets;
  - `d=D cm, off S cm` (`--shifts S`): handed over at D (the first of `--distances`) from off the oracle's path:
    while it drives, the env executes its command moved S cm sideways (in x-y, a direction drawn per episode from
    the reset's rng), so the policy starts S cm beside where the oracle would be, as its own misses are. A policy
    that grasps from there corrects a lateral error; one that misses from there does not, for want of a readout of
    the offset or of a correction it never learnt (the demos never leave the oracle's path): `--classify` and a
    policy trained on corrections (DART demos) tell which.

Each handover row also records how it was handed over: the share of episodes whose oracle already finished the
first sub-stage before it came within D (that row's grasp is then the oracle's), and the median distance and
oracle steps at the handover. `--classify` adds, per row, where the policy's episodes went (`failure_modes.classify`:
the closest approach to the named object, its x-y part, per class) and what the slow stream reads at the handover
(`handover_readout`: the privileged probe's error on the named object's position, in mm, and its x-y part): whether
the misses moved towards the object at all, and how precisely the slow tokens locate it there.

    python -m train.handover --model checkpoints/vanilla_sim_small --task pick_place --distances 10 6 3 \
        --episodes 200 --json docs/data/learn/handover_pick_place.json
"""
from __future__ import annotations

import argparse

import numpy as np

from train.contact_phase import ScriptedStart
from train.failure_modes import CANDIDATES, add_episode_args, make_probe, write_json
from train.main import DEFAULT_HELD  # train.main eval's held budget (a constant: no JAX is imported for it)

_SHIFT_SALT = 0x5F7  # folds the reset's rng into the off-path row's direction


class HandoverStart(ScriptedStart):
    """`env` whose `reset` runs the scripted controller until the right pads are within `distance_m` of the named
    object (or its first sub-stage is done, or `max_steps` control steps passed: default the task's horizon).
    `distance_m=None`: by steps alone, the oracle's first `max_steps` control steps (or to its first sub-stage)."""

    def __init__(self, env, task: str, distance_m: float | None, max_steps: int | None = None, shift_m: float = 0.0):
        if distance_m is None and not (isinstance(max_steps, int) and max_steps >= 0):
            raise ValueError(f"HandoverStart: by steps alone (distance_m=None) max_steps={max_steps!r}: expected an "
                             "integer >= 0")
        if distance_m is not None and not distance_m > 0:
            raise ValueError(f"HandoverStart: distance_m={distance_m!r}: expected > 0 (metres) or None")
        if not shift_m >= 0:
            raise ValueError(f"HandoverStart: shift_m={shift_m!r}: expected a sideways offset >= 0 (metres)")
        if env.spec.two_arms:
            raise ValueError(f"HandoverStart: task {task!r} is a two-arm task; the handover is by the right "
                             "gripper's distance to a one-arm task's named object")
        self.env, self.distance_m = env, None if distance_m is None else float(distance_m)
        self.max_steps = int(env.horizon if max_steps is None else max_steps)
        self.shift_m = float(shift_m)
        self._probe = make_probe(env, task)

    def executed_offset(self, state):
        """`shift_m` sideways on the right arm's x-y target, in a direction drawn from the reset's rng (or None)."""
        if self.shift_m == 0:
            return None
        import jax
        import jax.numpy as jnp
        from envs_mjx.env import ACTION_DIM, ARM_AXES
        angle = jax.random.uniform(jax.random.fold_in(state.info["rng"], _SHIFT_SALT), (), maxval=2 * jnp.pi)
        right_x = len(ARM_AXES) + ARM_AXES.index("x")  # the right arm's x, then y
        return jnp.zeros((ACTION_DIM,)).at[right_x:right_x + 2].set(self.shift_m * jnp.stack(
            [jnp.cos(angle), jnp.sin(angle)]))

    def lateral(self, state):
        """The right pads' midpoint's x-y distance to the named object's centre (m)."""
        import jax.numpy as jnp
        p = self._probe(state)
        return jnp.linalg.norm((p["pads"] - p["cands"][p["target"]])[:2])

    def distance(self, state):
        """The right pads' midpoint's distance to the named object's centre (m)."""
        import jax.numpy as jnp
        p = self._probe(state)
        return jnp.linalg.norm(p["pads"] - p["cands"][p["target"]])

    def handed_over(self, state):
        """Whether the oracle stops at `state`: the pads within the distance, or the first sub-stage done."""
        if self.distance_m is None:
            return state.stage >= 1
        return (self.distance(state) < self.distance_m) | (state.stage >= 1)


def handover_record(start: HandoverStart, resets, lp=None) -> dict:
    """For reset keys `[N]`, how `start` hands over: {"grasped_before": [N] bool (the oracle finished the first
    sub-stage first: the policy then starts holding), "distance_m": [N], "lateral_m": [N] (its x-y part),
    "oracle_steps": [N]}; with a loaded policy `lp` also `probe_readout`'s fields at the handed-over states (one
    pass of the oracle's loop for both)."""
    import jax

    def one(key):
        state, steps = start.run(key)
        out = {"grasped_before": state.stage >= 1, "distance_m": start.distance(state),
               "lateral_m": start.lateral(state), "oracle_steps": steps}
        return out if lp is None else {**out, **probe_readout(lp, state.obs)}
    return jax.device_get(jax.jit(jax.vmap(one))(resets))


def probe_readout(lp, obs) -> dict:
    """The privileged probe's readout of one observation (jittable): {"object_mm": the error on the named object's
    xyz, "object_xy_mm": its x-y part} (the policy's slow stream on its images and instruction, the probe of
    `cfg.aux_privileged`; the truth is `obs["privileged"]`)."""
    import jax.numpy as jnp
    from train.image_sensitivity import probe_error
    from train.normalization import normalize
    stats = lp.stats
    slow = {"images": obs["images"][None], "instruction": obs["instruction"][None]}
    target = normalize(obs["privileged"], stats.privileged_mean, stats.privileged_std)[None]
    err = probe_error(lp.params, slow, target, lp.cfg, stats.privileged_std)[0]  # [P] metres
    return {"object_mm": 1e3 * jnp.linalg.norm(err[:3]), "object_xy_mm": 1e3 * jnp.linalg.norm(err[:2])}


def handover_readout(lp, start: HandoverStart, resets) -> dict:
    """`probe_readout` at the handed-over states of reset keys `[N]`: {"object_mm": [N], "object_xy_mm": [N]}."""
    rec = handover_record(start, resets, lp)
    return {k: rec[k] for k in ("object_mm", "object_xy_mm")}


def handover(model: str, task: str, distances_cm, episodes: int = 200, batch: int = 100, seed: int = 1000,
             exec_steps: int = 16, exec_steps_held: int | None = DEFAULT_HELD, oracle: bool = True,
             after_steps=(), reset_row: bool = True, shifts_cm=(), classify_rows: bool = False) -> dict:
    """The rows of the module docstring for the checkpoint at `model` on `task`'s `episodes` eval episodes (eval
    seed `seed`; the chunk schedule of `train.main eval`: `exec_steps` free, `exec_steps_held` holding)."""
    import jax
    import jax.numpy as jnp

    import envs_mjx
    from envs_mjx.rollout import episode
    from train.evaluate import EvalConfig, episode_keys, make_rollout, run_episodes, summarize, task_salt
    from train.failure_modes import classify
    from train.trainer import load_policy

    lp = load_policy(model)
    ecfg = EvalConfig(episodes=episodes, batch=min(batch, episodes), exec_steps=exec_steps, seed=seed,
                      exec_steps_held=exec_steps_held)
    env = envs_mjx.make(task, image_size=lp.cfg.image_size)
    resets = jnp.concatenate([r for _, r in episode_keys(seed, task_salt(task), episodes, ecfg.batch)])[:episodes]
    out = {"model": model, "step": lp.meta["step"], "sha256": lp.meta["sha256"], "task": task, "eval_seed": seed,
           "episodes": episodes, "exec_steps": exec_steps, "exec_steps_held": exec_steps_held, "rows": {}}

    def report(label, row):
        out["rows"][label] = row
        how = row.get("handover")
        print(f"[handover] {task} {label:9s} " + "  ".join(
            f"{s['name']} {s['rate']:.3f} [{s['ci95'][0]:.2f}, {s['ci95'][1]:.2f}]" for s in row["stages"])
            + ("" if how is None else f"  (oracle grasped first {how['grasped_before_share']:.2f}, "
                                      f"{how['distance_mm_median']:.0f} mm ({how['lateral_mm_median']:.0f} mm "
                                      f"sideways) after {how['oracle_steps_median']:.0f} steps)")
            + ("" if "classes" not in row or row["classes"]["reached_none"]["xy_mm_median"] is None else
               "  misses' closest x-y {:.0f} mm".format(row["classes"]["reached_none"]["xy_mm_median"]))
            + ("" if "readout" not in row else "  probe at the handover {:.0f} mm (x-y {:.0f})".format(
                row["readout"]["object_mm_median"], row["readout"]["object_xy_mm_median"])),
            flush=True)

    starts = ([("reset", None)] if reset_row else []) + \
        [(f"d={d:g}cm", HandoverStart(env, task, d / 100.0)) for d in distances_cm] + \
        [(f"k={k}", HandoverStart(env, task, None, max_steps=int(k))) for k in after_steps] + \
        [(f"d={distances_cm[0]:g}cm,off{s:g}cm", HandoverStart(env, task, distances_cm[0] / 100.0, shift_m=s / 100.0))
         for s in shifts_cm]
    for label, start in starts:
        rollout = make_rollout(start or env, lp.cfg, ecfg, lp.stats, compute=lp.compute,
                               probe=make_probe(env, task) if classify_rows else None)
        reached, diag, *trace = run_episodes(rollout, lp.params, task_salt(task), ecfg, keep=1.0)
        row = summarize(reached, env.stage_names, diag)
        if classify_rows:
            tr = trace[0]
            row["classes"] = classify(reached[:, 0], tr["pads"], tr["cands"], tr["target"][:, 0])
        if start is not None:
            read = classify_rows and bool(lp.cfg.aux_privileged)
            rec = handover_record(start, resets, lp if read else None)
            if read:
                row["readout"] = {k + "_median": float(np.median(rec[k])) for k in ("object_mm", "object_xy_mm")}
            row["handover"] = {"distance_cm": None if start.distance_m is None else start.distance_m * 100,
                               "max_steps": start.max_steps, "shift_cm": start.shift_m * 100,
                               "grasped_before_share": float(np.mean(rec["grasped_before"])),
                               "distance_mm_median": float(np.median(rec["distance_m"]) * 1e3),
                               "lateral_mm_median": float(np.median(rec["lateral_m"]) * 1e3),
                               "oracle_steps_median": float(np.median(rec["oracle_steps"])),
                               "grasped_before": np.asarray(rec["grasped_before"]).astype(int).tolist()}
        report(label, row)
    if oracle:
        final = jax.device_get(jax.jit(jax.vmap(lambda k: episode(env, k, record=None)[0].stage))(resets))
        reached = np.asarray(final)[:, None] > np.arange(len(env.stage_names))[None, :]
        report("oracle", summarize(reached, env.stage_names, {}))
    return out


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m train.handover", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", required=True, help="checkpoint or stage folder")
    p.add_argument("--task", default="pick_place", choices=sorted(CANDIDATES), help="a one-arm task")
    p.add_argument("--distances", nargs="*", type=float, default=[10.0, 6.0, 3.0], metavar="CM",
                   help="handover distances (cm), each a row")
    p.add_argument("--after-steps", nargs="*", type=int, default=[], metavar="K",
                   help="also rows handed over after the oracle's first K control steps")
    p.add_argument("--shifts", nargs="*", type=float, default=[], metavar="CM",
                   help="also rows handed over at the first of --distances from S cm beside the oracle's path")
    p.add_argument("--no-reset", action="store_true", help="skip the row without a handover")
    p.add_argument("--classify", action="store_true", help="also where each row's episodes went (failure classes) "
                   "and the privileged probe's readout at the handover")
    add_episode_args(p)
    p.add_argument("--no-oracle", action="store_true", help="skip the scripted controller's row")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    if a.episodes < 1 or a.batch < 1 or a.exec_steps < 1 or (a.exec_steps_held or 0) < 0:
        p.error("--episodes, --batch and --exec-steps must be >= 1, --exec-steps-held >= 0")
    if any(not d > 0 for d in a.distances):
        p.error(f"--distances {a.distances}: each must be > 0 (cm)")
    if any(not s >= 0 for s in a.shifts) or (a.shifts and not a.distances):
        p.error(f"--shifts {a.shifts}: each must be >= 0 (cm), with at least one --distances to hand over at")
    if any(k < 0 for k in a.after_steps):
        p.error(f"--after-steps {a.after_steps}: each must be >= 0")
    from train.main import held_budget
    out = handover(a.model, a.task, a.distances, a.episodes, a.batch, a.seed, a.exec_steps,
                   held_budget(a.exec_steps, a.exec_steps_held, None), oracle=not a.no_oracle,
                   after_steps=a.after_steps, reset_row=not a.no_reset, shifts_cm=a.shifts,
                   classify_rows=a.classify)
    write_json(a.json, out)


if __name__ == "__main__":
    main()
