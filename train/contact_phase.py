"""The paper's protocol for the tactile baselines (Sec. 4.2): trained on the contact phase of the demos only, and
evaluated from the grasped configuration ("we manually place the robot in an ideal initial configuration, e.g.
already grasping the stamp").

- `contact_phase(stages_done)`: a `DemoDataset` `select` that starts every episode at its first frame with
  `stages_done[task]` sub-stages done (the task's `contact_stage`: the grasps before the contact-rich sub-stage) and
  drops the episodes that never get there; the normalization stats are then those of the contact phase.
- `GraspedStart(env)`: the env whose `reset` runs the task's scripted controller (with its touch) from the usual reset
  until those sub-stages are done (at most `max_steps` control steps), so the policy starts holding the object; the
  grasp sub-stages count as reached (as the paper, whose baselines show "-" there). `step` is the env's, so
  `train.evaluate.make_rollout` runs it as any env; the policy then gets the task's whole horizon.
- `ScriptedStart`: the base of such env wrappers (`train.handover.HandoverStart` is another): `reset` runs the
  scripted controller until `handed_over(state)`, `contact_phase.scripted_until`.
- `train_baseline(...)`: one training stage of a baseline (`config.BASELINES`) on the contact phase, sized like the
  pretrained checkpoint: VTLA starts from its slow stream (the VLM stand-in: VTLA builds on a pretrained VLM), RDP
  from scratch, its PCA fitted on the contact frames' markers. It resumes in its folder like every stage.
"""
from __future__ import annotations

import dataclasses

import numpy as np

EPISODE_FIELDS = ("instruction", "task_id", "noisy")  # per-episode fields of the shards; every other field is per frame


def contact_stages(tasks) -> dict[str, int]:
    """{task: sub-stages done when the contact phase starts} (`TaskSpec.contact_stage`; contact-rich tasks only)."""
    import envs_mjx.tasks as tasks_lib
    out = {}
    for task in tasks:
        n = tasks_lib.get(task).contact_stage
        if n is None:
            raise ValueError(f"task {task!r} has no contact-rich sub-stage (contact_stage None): no contact phase")
        out[task] = n
    return out


def contact_phase(stages_done: dict[str, int]):
    """A `DemoDataset(select=...)`: the episodes cut to start at their first frame with `stages_done[task]` sub-stages
    done (frames are the state before each action, so that frame is the first one holding the object)."""
    def select(ds):
        if "stage" not in ds.data:
            raise ValueError("the contact phase needs the demos' per-frame 'stage': DemoDataset(extra_fields=('stage',))")
        import envs_mjx.tasks as tasks_lib
        ids = ds.manifest.get("task_ids") or {t: tasks_lib.task_id(t) for t in ds.tasks}
        need = np.zeros(len(ds.length), np.int64)
        for task, n in stages_done.items():
            need[ds.data["task_id"] == ids[task]] = n
        horizon = ds.data["action"].shape[1]
        there = (ds.data["stage"] >= need[:, None]) & (np.arange(horizon)[None] < ds.length[:, None])
        keep = np.flatnonzero(there.any(1))
        if not keep.size:
            raise ValueError(f"{ds.root}: no demo episode reaches the contact phase of {sorted(stages_done)}")
        start = there[keep].argmax(1)
        idx = np.minimum(start[:, None] + np.arange(horizon)[None], ds.length[keep, None] - 1)
        data = {k: v[keep] if k in EPISODE_FIELDS else v[keep[:, None], idx] for k, v in ds.data.items()}
        return data, (ds.length[keep] - start).astype(np.int32)

    return select


class ScriptedStart:
    """`env` whose `reset` runs the scripted controller from the usual reset until `self.handed_over(state)` (or
    `self.max_steps` control steps passed), then hands the state to whoever steps it; `step` and every other
    attribute (horizon, stage_names, spec, ...) are the env's. Subclasses set `env`, `max_steps`, `handed_over`."""

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, key):
        return self.run(key)[0]

    def run(self, key):
        """(the handed-over state, the oracle's control steps) from the reset of `key`."""
        state = self.env.reset(key)
        return scripted_until(self.env, state, self.handed_over, self.max_steps, self.executed_offset(state))

    def executed_offset(self, state):
        """What the env executes on top of the oracle's command during the scripted part (`[14]`, or None: the
        oracle's command as it is); `state` is the reset's. Subclasses that move the oracle off its path set it."""
        return None

    def step(self, state, action):
        return self.env.step(state, action)


class GraspedStart(ScriptedStart):
    """`env` whose episodes start in the grasped configuration: `reset` runs the scripted controller until the
    sub-stages before `env.spec.contact_stage` are done (or `max_steps` control steps passed)."""

    def __init__(self, env, max_steps: int | None = None):
        if env.spec.contact_stage is None:
            raise ValueError(f"task {env.spec.name!r} has no contact phase to start in")
        self.env = env
        self.stages_done = int(env.spec.contact_stage)
        self.max_steps = int(max_steps or env.horizon)

    def handed_over(self, state):
        return state.stage >= self.stages_done


def scripted_until(env, state, stop, max_steps: int, offset=None):
    """Run the task's scripted controller (with its touch) from `state` until `stop(state)` (a bool scalar) holds or
    `max_steps` control steps passed (jittable: one `lax.while_loop`). Returns (the state, the control steps run);
    the state starts a fresh episode (`done` False, its step count 0), so a policy handed it gets the task's whole
    horizon. `offset` (`[14]` or None): added to every command the env executes (the oracle's target moved, e.g.
    sideways: `train.handover`'s off-path rows); the oracle itself is not told."""
    import jax
    import jax.numpy as jnp
    from envs_mjx.rollout import scripted_policy
    init, act = scripted_policy(env)

    def going(carry):
        state, _, steps = carry
        return jnp.logical_not(stop(state)) & (steps < max_steps)

    def control(carry):
        state, cstate, steps = carry
        action, cstate = act(cstate, state)
        return env.step(state, action if offset is None else action + offset), cstate, steps + 1

    state, _, steps = jax.lax.while_loop(going, control, (state, init(state), jnp.zeros((), jnp.int32)))
    return state._replace(done=jnp.zeros((), bool), info={**state.info, "step": jnp.zeros((), jnp.int32)}), steps


def load_contact_phase(demos: str, tasks, cfg, relative_chunk: int = 0, per_step_stats: bool = False):
    """The `DemoDataset` of `tasks`' contact phases, with the fields model `cfg` reads (`per_step_stats`: action
    stats per chunk step, `train.normalization`)."""
    from train.dataset import DemoDataset
    return DemoDataset(demos, tasks=list(tasks), tactile_format=cfg.tactile_format if cfg.uses_touch else None,
                       relative_chunk=relative_chunk, privileged=cfg.reads_privileged, extra_fields=("stage",),
                       per_step_stats=per_step_stats,
                       select=contact_phase(contact_stages(tasks)))


def baseline_config(init_cfg, variant: str):
    """The baseline `variant`'s config: the pretrained checkpoint's architecture (sizes, stem, proprio), probe off."""
    return dataclasses.replace(init_cfg, variant=variant, aux_privileged=0.0)


def train_baseline(out: str, variant: str, init, demos: str, tasks, tcfg, mesh, *, progress: bool = True,
                   max_seconds: float | None = None):
    """Train baseline `variant` ("VTLA" | "RDP") on the contact phase of `demos` (`tasks`) into stage folder `out`;
    `init`: the pretrained `LoadedPolicy` it is sized like (and, for VTLA, whose slow stream it starts from). The
    action space (absolute or relative) is the pretrained one. Returns `train_stage`'s (state, stats)."""
    from atvla_jax.baselines import rdp
    from train.trainer import LoadedPolicy, train_stage
    cfg = baseline_config(init.cfg, variant)
    dataset = load_contact_phase(demos, tasks, cfg, cfg.chunk if init.stats.relative_actions else 0,
                                 per_step_stats=init.stats.per_step)
    if variant == "VTLA":
        start = {"slow": init.params["slow"]}
    else:
        valid = np.arange(dataset.horizon)[None] < dataset.length[:, None]
        start = {"fixed": {"pca": rdp.fit_pca(dataset.data["marker2d"][valid])}}
    seed = LoadedPolicy(params=start, cfg=cfg, stats=dataset.stats, meta={"step": 0}, weights=init.weights)
    if progress:
        print(f"[baseline] {variant} on the contact phase of {', '.join(dataset.tasks)} ({dataset.num_episodes} "
              f"episodes, {int(dataset.length.sum())} frames), {tcfg.steps} steps x {tcfg.batch_size} -> {out}",
              flush=True)
    return train_stage(out, cfg, tcfg, dataset, mesh, init_from=seed, progress=progress, desc=f"baseline {variant}",
                       max_seconds=max_seconds)
