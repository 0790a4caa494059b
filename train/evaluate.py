"""Closed-loop evaluation in MJX: episodes vmapped, the whole episode one jitted lax.scan.

Schedule inside the loop (paper Sec. 3.3-3.4). The policy "ticks" every `exec_steps` control steps
(default 1: every control step, 25 Hz). At each tick the fast stream samples a fresh action chunk from
the current state and touch, and the first `exec_steps` actions of that chunk are executed (receding
horizon; the rest of the chunk is discarded). With `exec_steps_held` set, the number executed depends on the grip:
`exec_steps` while both grippers are free, `exec_steps_held` while one holds something (proprioception only: its
measured closure trails the last commanded closure by more than `HELD_GAP`, i.e. the fingers are blocked; on the
scripted demos of the six tasks this agrees with the contact flag on 92-99% of the steps). The episode then ticks
every gcd(exec_steps, exec_steps_held) control steps (4 for 16 and 4: the compute of 4 per chunk), executing that
many actions of the chunk in hand, and re-plans at a tick where the chunk has run its budget. `held_switch` says
when the grip is read: "plan" (default) sets each chunk's budget when it is planned, so a grasp that closes
during a free chunk does not cut it short; "tick" reads it at every tick, so a closing grasp re-plans at once.

The slow stream (cameras + instruction -> SlowCache) is refreshed at a tick when the gate was inactive at the
previous tick (1:1) or when the cache has served `slow_ratio` fast calls (3:1 while the gate is active). Only dual-stream variants (Ex3, Ex5, Ex7) run
3:1; the others were trained 1:1 and run 1:1. Under vmap the refresh is a per-episode select, so the
slow stream is computed every tick and the schedule decides which cache each episode reads: the
behaviour is the paper's, the compute saving is only realised at batch 1 (serving).

Touch at inference, one compiled rollout for all three (a traced keep probability):
`with` = the sensor as is; `zeros` = touch replaced by zeros every step; `dropout` = each control
step the whole touch reading is lost (zeroed) with probability `dropout_p`.
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx.env import GRIP_DIMS
from envs_mjx.rollout import Controller, run_episode
from train import policy, temporal_ensemble
from train.action_space import decode
from train.normalization import NormStats, normalize
from train.wilson import wilson_interval


@dataclasses.dataclass(frozen=True, kw_only=True)
class EvalConfig:
    episodes: int = 16     # per task and touch mode
    batch: int = 16        # episodes per jitted rollout call (the vmap width)
    horizon: int = 0       # control steps per episode; 0 = the task's horizon
    exec_steps: int = 1    # actions executed from each fresh chunk before the next fast-stream call
    slow_ratio: int = 3    # fast calls per slow-stream call while the gate is active (dual-stream variants)
    dropout_p: float = 0.5
    seed: int = 1000
    demo_seed: int | None = None  # set: reset episode i from the demo key of `envs_mjx.generate --seed demo_seed`
    # (episode i of the demos, same scene) instead of a key drawn from `seed`: the "memorize" rung
    temporal_ensemble: float | None = None  # set: ACT's temporal ensembling with weight exp(-k * i) (exec_steps 1)
    exec_steps_held: int | None = None  # set: actions executed per chunk while a gripper holds (exec_steps: while free)
    held_switch: str = "plan"  # when the grip sets the budget: "plan" (each chunk's, when it is planned) or "tick"
    samples: int = 1  # noise samples of each planned chunk, averaged (in normalized action units) into the one run

    def __post_init__(self):
        low = {"episodes": 1, "batch": 1, "horizon": 0, "exec_steps": 1, "slow_ratio": 1, "seed": 0,
               "exec_steps_held": 1, "samples": 1}
        for name, lo in low.items():
            value = getattr(self, name)
            if name == "exec_steps_held" and value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
                raise ValueError(f"EvalConfig: {name}={value!r}: expected an integer >= {lo}")
        if self.demo_seed is not None and (not isinstance(self.demo_seed, (int, np.integer)) or self.demo_seed < 0):
            raise ValueError(f"EvalConfig: demo_seed={self.demo_seed!r}: expected None or an integer >= 0")
        if self.held_switch not in ("plan", "tick"):
            raise ValueError(f"EvalConfig: held_switch={self.held_switch!r}: expected 'plan' or 'tick'")
        if not 0.0 <= self.dropout_p <= 1.0:
            raise ValueError(f"EvalConfig: dropout_p={self.dropout_p!r}: expected a probability in [0, 1]")
        if self.temporal_ensemble is not None:
            k = self.temporal_ensemble
            if isinstance(k, bool) or not isinstance(k, (int, float)) or not np.isfinite(k) or k < 0:
                raise ValueError(f"EvalConfig: temporal_ensemble={k!r}: expected None or a finite k >= 0")
            if self.exec_steps != 1:
                raise ValueError(f"EvalConfig: temporal_ensemble re-plans every control step: exec_steps must be 1, "
                                 f"not {self.exec_steps}")
            if self.exec_steps_held is not None:
                raise ValueError("EvalConfig: temporal_ensemble and exec_steps_held are two chunk schedules: set one")


BATCH_AXIS = "episodes"  # the rollout's vmap axis: the held schedule plans at a tick where any episode re-plans
HELD_GAP = 0.1  # commanded minus measured closure (of 1 = fully closed) above which a gripper counts as holding


def holding(state, last_action):
    """[] bool: does either gripper hold something? Its fingers stop short of the closure last commanded
    (`state`, `last_action`: [14], the layout of docs/interfaces.md; grip dims `envs_mjx.env.GRIP_DIMS`)."""
    grip = jnp.asarray(GRIP_DIMS)
    return jnp.max(last_action[grip] - state[grip]) > HELD_GAP


def touch_modes(cfg: policy.Config, ecfg: EvalConfig) -> dict[str, float]:
    """{mode: keep probability}; a model without touch has a single mode."""
    if not cfg.uses_touch:
        return {"none": 1.0}
    return {"with": 1.0, "zeros": 0.0, "dropout": 1.0 - ecfg.dropout_p}


def make_rollout(env, cfg: policy.Config, ecfg: EvalConfig, stats: NormStats, record: bool = False,
                 compute: policy.Compute = policy.COMPUTE, probe=None):
    """jit(params, keys [B], reset_keys [B], keep_prob) -> (reached [B, n_stages] bool, diagnostics {name: [B]}).

    `record`: a third output, per control step {images, force6d, contact, gate_prob, gate_on, stage, slow_refresh,
    qpos} `[B, T, ...]` (what `train.video` draws; qpos for its third-person render). `compute`: how the policy
    runs (`config.Compute`). `probe(state) -> pytree`: also returned per control step `[B, T, ...]` (after the
    video record when both are asked), e.g. object positions for `train.failure_modes`.

    The episode is `envs_mjx.rollout.run_episode` with the policy as its controller (`policy_controller`). The
    normalization stats enter as traced arguments, not constants, so two models of one config compile to the
    same program (one compile per task and config, reused through the persistent compilation cache)."""
    horizon = ecfg.horizon or env.horizon
    budgets = (min(ecfg.exec_steps, cfg.chunk), min(ecfg.exec_steps_held or 1, cfg.chunk))  # (free, holding)
    held_schedule = ecfg.exec_steps_held is not None  # ticks of gcd(budgets) actions, a re-plan when one is used
    n_exec = math.gcd(*budgets) if held_schedule else budgets[0]
    ticks = max(1, horizon // n_exec)
    ratio = ecfg.slow_ratio if (cfg.dual_stream and cfg.uses_gate) else 1

    def slow_inputs(obs):
        return {"images": obs["images"][None], "instruction": obs["instruction"][None]}

    def fast_inputs(obs, keep, stats):
        inputs = {"state": normalize(obs["state"], stats.state_mean, stats.state_std)[None]}
        if cfg.privileged_dim:
            inputs["privileged"] = normalize(obs["privileged"], stats.privileged_mean, stats.privileged_std)[None]
        if cfg.uses_touch:
            fmt = cfg.tactile_format
            inputs["tactile"] = {fmt: (obs["tactile"][fmt] * keep)[None]}
        return inputs

    def policy_controller(params, stats, key, keep_prob) -> Controller:
        """The policy as the episode's controller: each tick a fresh chunk from the fast stream (on a SlowCache
        refreshed by the schedule), of which the first `n_exec` actions run; under the held schedule, each tick the
        next `n_exec` actions of the chunk in hand, and a fresh chunk when it has run its budget (free or holding)."""
        def slow(s):
            return policy.slow_stream(params, slow_inputs(s.obs), cfg, compute)

        def init(s):
            """(cache, fast calls it has served, gate on at the last tick, key, temporal ensemble or None, the
            chunk in hand or None): the last is (chunk [H, 14], actions of it executed, its gate prob, its budget)
            under the held schedule, its count at H so that the first tick plans."""
            cache = jax.tree.map(jnp.zeros_like, jax.eval_shape(lambda: slow(s)))
            ens = None if ecfg.temporal_ensemble is None else temporal_ensemble.init(cfg.chunk, cfg.action_dim)
            hand = None
            if held_schedule:
                hand = (jnp.zeros((cfg.chunk, cfg.action_dim)), jnp.asarray(cfg.chunk, jnp.int32), jnp.zeros(()),
                        jnp.asarray(budgets[0], jnp.int32))
            return cache, jnp.zeros((), jnp.int32), jnp.zeros((), bool), key, ens, hand

        def plan(cache, since, gate_on, key, s):
            """One fast-stream call (on a SlowCache the schedule refreshes or keeps): (chunk [H, 14] absolute
            targets, (cache, since, gate_on, key) after it, info)."""
            key, k_fast, k_drop = jax.random.split(key, 3)
            refresh = jnp.logical_or(~gate_on, since >= ratio)
            cache = jax.lax.cond(refresh, lambda: slow(s), lambda: cache)
            since = jnp.where(refresh, 1, since + 1)
            keep = (jax.random.uniform(k_drop) < keep_prob).astype(jnp.float32)
            inputs = fast_inputs(s.obs, keep, stats)
            if ecfg.samples == 1:
                actions, prob = policy.fast_stream(params, cache, inputs, k_fast, cfg, compute)
            else:  # the chunk's mean over `samples` noise draws (same cache, same inputs: the gate's prob is one)
                actions, prob = jax.vmap(lambda k: policy.fast_stream(params, cache, inputs, k, cfg, compute))(
                    jax.random.split(k_fast, ecfg.samples))
                actions, prob = actions.mean(0), prob[0]
            chunk = decode(actions[0], s.obs["state"], stats)  # [H, 14] absolute targets
            gate_on = (prob[0] > cfg.gate_threshold) if cfg.uses_gate else jnp.zeros((), bool)
            info = {"gate_prob": prob[0], "gate_on": gate_on, "slow_refresh": refresh, "planned": jnp.ones((), bool)}
            return chunk, (cache, since, gate_on, key), info

        def act(carry, s):
            cache, since, gate_on, key, ens, hand = carry
            if hand is None:
                chunk, planner, info = plan(cache, since, gate_on, key, s)
                if ecfg.temporal_ensemble is not None:  # n_exec == 1: the weighted mean over the chunks so far
                    action, ens = temporal_ensemble.step(ens, chunk, ecfg.temporal_ensemble)
                    chunk = action[None]
                return chunk[:n_exec], (*planner, ens, None), info
            old, used, old_prob, old_budget = hand
            budget = jnp.where(holding(s.obs["state"], old[jnp.maximum(used - 1, 0)]), budgets[1], budgets[0])
            replan = used >= (budget if ecfg.held_switch == "tick" else old_budget)
            # The streams run at a tick only where some episode of the batch re-plans: a branch on the batch's any
            # (under `vmap` a per-episode `cond` would be a select, computing both streams every tick).
            kept = (old, (cache, since, gate_on, key),
                    {"gate_prob": old_prob, "gate_on": gate_on, "slow_refresh": jnp.zeros((), bool),
                     "planned": jnp.zeros((), bool)})
            chunk, planner, info = jax.lax.cond(jax.lax.pmax(replan.astype(jnp.int32), BATCH_AXIS) > 0,
                                                lambda: plan(cache, since, gate_on, key, s), lambda: kept)
            budget = jnp.where(replan, budget, old_budget)  # "plan": the new chunk's, read as it is planned
            planner = jax.tree.map(lambda new, cur: jnp.where(replan, new, cur), planner, (cache, since, gate_on, key))
            chunk = jnp.where(replan, chunk, old)
            used = jnp.where(replan, 0, used)
            prob = jnp.where(replan, info["gate_prob"], old_prob)
            info = {"gate_prob": prob, "gate_on": planner[2], "slow_refresh": info["slow_refresh"] & replan,
                    "planned": replan}
            actions = jax.lax.dynamic_slice_in_dim(chunk, used, n_exec)
            return actions, (*planner, ens, (chunk, used + n_exec, prob, budget)), info

        return Controller(init, act)

    def frame(s, action, nxt, info):
        out = {"gate_on": info["gate_on"], "in_contact": nxt.obs["contact"] > 0.5, "slow_refresh": info["slow_refresh"],
               "planned": info["planned"]}
        if record:
            out["video"] = {"images": nxt.obs["images"], "force6d": nxt.obs["tactile"]["force6d"],
                            "contact": nxt.obs["contact"], "gate_prob": info["gate_prob"], "gate_on": info["gate_on"],
                            "stage": nxt.stage, "slow_refresh": info["slow_refresh"], "qpos": nxt.data.qpos}
        if probe is not None:
            out["probe"] = probe(nxt)
        return out

    def episode(params, arrays, key, k_reset, keep_prob):
        stats = NormStats(**arrays, relative_actions=relative)
        s, frames = run_episode(env, policy_controller(params, stats, key, keep_prob), k_reset, ticks, frame)
        gate_on, contact = frames["gate_on"], frames["in_contact"]
        steps = float(ticks * n_exec)
        diag = {"gate_on": gate_on.sum().astype(jnp.float32) / steps,
                "contact": contact.sum().astype(jnp.float32) / steps,
                "gate_agrees": (gate_on == contact).sum().astype(jnp.float32) / steps,
                "slow_calls": frames["slow_refresh"].sum().astype(jnp.float32) / frames["planned"].sum(),
                "plans_per_step": frames["planned"][::n_exec].sum().astype(jnp.float32) / steps}
        reached = s.success  # sticky: every sub-stage the episode ever reached
        extra = ((frames["video"],) if record else ()) + ((frames["probe"],) if probe is not None else ())
        return (reached, diag) + extra

    relative = stats.relative_actions
    arrays = {k: jnp.asarray(v) for k, v in stats._asdict().items() if k != "relative_actions" and v is not None}
    rollout = jax.jit(jax.vmap(episode, in_axes=(None, None, 0, 0, None), axis_name=BATCH_AXIS))
    return lambda params, keys, reset_keys, keep_prob: rollout(params, arrays, keys, reset_keys, keep_prob)


def stage_counts(reached: np.ndarray) -> np.ndarray:
    """Successes per sub-stage [n_stages]: stage j counts when it and all earlier ones were reached."""
    return np.cumprod(np.asarray(reached, bool), axis=1).sum(0).astype(int)


def summarize(reached: np.ndarray, stage_names, diag: dict) -> dict:
    """Per sub-stage successes with Wilson CIs, the diagnostics' means, and `stages_reached` [N]: per episode the
    number of consecutive sub-stages it reached (stage j succeeded iff > j), so two evals of the same episodes can
    be paired (`python -m train.paired`)."""
    n = int(reached.shape[0])
    stages = []
    for name, x in zip(stage_names, stage_counts(reached)):
        lo, hi = wilson_interval(int(x), n)
        stages.append({"name": name, "successes": int(x), "episodes": n, "rate": x / max(n, 1), "ci95": [lo, hi]})
    per_episode = np.cumprod(np.asarray(reached, bool), axis=1).sum(1).astype(int).tolist() if n else []
    return {"stages": stages, **{k: float(np.mean(v)) for k, v in diag.items()}, "stages_reached": per_episode}


def task_salt(task: str, demo_seed: int | None = None) -> int:
    """The `task_index` of `episode_keys` for `task`: 0 for unseen scenes, so a task's episodes depend on the eval
    seed alone (not on which other tasks are evaluated with it, nor in which order); the registry task id with
    `demo_seed`, as `envs_mjx.generate` salts demo i's reset key."""
    import envs_mjx.tasks as tasks_lib
    return tasks_lib.task_id(task) if demo_seed is not None else 0


def episode_keys(seed: int, task_index: int, episodes: int, batch: int, demo_seed: int | None = None):
    """[(policy keys [batch], reset keys [batch])] per rollout call, identical across models and touch modes
    (paired comparison). `demo_seed`: reset keys are the demos' (`envs_mjx.rollout.episode_keys(demo_seed, n,
    salt=task_index)`, `task_index` then being the registry task id), so episode i replays demo i's scene."""
    base = jax.random.fold_in(jax.random.PRNGKey(seed), task_index)
    keys = jax.random.split(base, episodes)
    split = jax.vmap(jax.random.split)(keys)  # [N, 2, 2]
    resets, policy_keys = split[:, 0], split[:, 1]
    if demo_seed is not None:
        from envs_mjx.rollout import episode_keys as demo_keys
        resets = demo_keys(demo_seed, episodes, task_index)
    pad = (-episodes) % batch
    if pad:
        policy_keys = jnp.concatenate([policy_keys, policy_keys[:pad]])
        resets = jnp.concatenate([resets, resets[:pad]])
    return [(policy_keys[i:i + batch], resets[i:i + batch]) for i in range(0, policy_keys.shape[0], batch)]


def run_episodes(rollout, params, task_index: int, ecfg: EvalConfig, keep: float, progress=None) -> tuple:
    """`rollout`'s outputs (numpy) over the `ecfg.episodes` episodes of one task (`episode_keys`), in batches of
    `ecfg.batch`, concatenated along episodes and cut to `ecfg.episodes` (the pad of the last batch dropped)."""
    parts = []
    for keys, resets in episode_keys(ecfg.seed, task_index, ecfg.episodes, ecfg.batch, ecfg.demo_seed):
        parts.append(jax.device_get(rollout(params, keys, resets, jnp.float32(keep))))
        if progress is not None:
            progress.update(keys.shape[0])
    return jax.tree.map(lambda *x: np.concatenate(x)[:ecfg.episodes], *parts)


def evaluate_task(rollout, params, env, task_index: int, ecfg: EvalConfig, modes: dict, progress=None) -> dict:
    """{mode: summary} over `ecfg.episodes` episodes of one task (same episodes for every mode); each summary also
    records the task's physics revision (`TaskSpec.physics`), so that evals made before and after a physics fix are
    not paired as if they were of the same episodes (`train.paired`)."""
    out = {}
    for mode, keep in modes.items():
        reached, diag = run_episodes(rollout, params, task_index, ecfg, keep, progress)
        out[mode] = {**summarize(reached, env.stage_names, diag), "physics": int(env.spec.physics)}
    return out
