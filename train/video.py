"""Episode videos of a policy: what the cameras saw, beside the touch, the gate and the sub-stages.

    python -m train.main eval --models checkpoints/vanilla_sim_small --eval-tasks stamp --episodes 8 --video 2

Each frame: a third-person view (envs_mjx/third_person.py: our ray caster at 208 px, or MuJoCo's renderer where
GL exists, rendered after the episode from its recorded qpos), beside it the three camera views (head, left wrist,
right wrist) upsampled 4x, and under them a chart of the whole episode with a cursor at the current step: the
normal force of each of the four pads, the contact label, the gate's probability with the steps where the tactile
token was the query shaded, and the sub-stage timeline; a header names the active query and the sub-stages
reached. MP4 (H.264 through PyAV, the `lerobot` extra; yuv420p, which every player shows) or, without PyAV, an
animated GIF (Pillow, which matplotlib brings).

`record_episodes` runs the closed-loop rollout of `train.evaluate` with `record=True` (one more compile per
task and model); `episode_frames` and `write_video` (numpy / matplotlib) live in `envs_mjx.episode_video`, which
the scripted-oracle videos of `envs_mjx.demo_check --video K` draw with too.
"""
from __future__ import annotations

import numpy as np

# the frame drawing is shared with the scripted-oracle videos (envs_mjx.demo_check --video)
from envs_mjx.episode_video import (CAMERAS, CHART_HEIGHT, HEADER_HEIGHT, PAD_NAMES, SCALE,  # noqa: F401
                                    episode_frames, third_person_size, write_episode, write_video)


def record_episodes(env, lp, ecfg, task_index: int, episodes: int, keep: float = 1.0) -> tuple[np.ndarray, dict, dict]:
    """(reached [N, n_stages], records {name: [N, T, ...]}, the episodes' parameters {name: [N, ...]}) of the first
    `episodes` evaluation episodes."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from train.evaluate import episode_keys, make_rollout

    ecfg = dataclasses.replace(ecfg, episodes=episodes, batch=episodes)
    rollout = make_rollout(env, lp.cfg, ecfg, lp.stats, record=True)
    keys, resets = episode_keys(ecfg.seed, task_index, episodes, episodes, ecfg.demo_seed)[0]
    reached, _, records = jax.device_get(rollout(lp.params, keys, resets, jnp.float32(keep)))
    params = jax.device_get(jax.jit(jax.vmap(env.episode_params))(resets))
    return np.asarray(reached), {k: np.asarray(v) for k, v in records.items()}, params


def write_videos(env, lp, ecfg, task: str, task_index: int, label: str, episodes: int, out: str,
                 view: str = "auto") -> list[str]:
    """Record `episodes` episodes of one model on one task and write one video each under `out`; returns the
    files (named <task>_<label>_ep<i>_<success|failure>.mp4). `view`: the third-person panel's backend
    (envs_mjx/third_person.py: auto | raycast | mujoco), or "off"."""
    reached, records, params = record_episodes(env, lp, ecfg, task_index, episodes)
    from envs_mjx.third_person import episode_views
    size = third_person_size(records["images"].shape[-2])
    views, caption = episode_views(env, params, records["qpos"], size, view)
    return [write_episode(out, task, label, i, {k: v[i] for k, v in records.items()}, reached[i], env.stage_names,
                          views[i], caption) for i in range(episodes)]
