"""The baselines' protocol (train/contact_phase.py): demos cut to the contact phase, episodes started grasping, and a
baseline running in the closed-loop rollout from that start."""
import dataclasses
import json
import os
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atvla_jax import config
from envs_mjx.env import State
from envs_mjx.task import Controller
from train import policy
from train.contact_phase import GraspedStart, contact_phase
from train.dataset import DemoDataset
from train.evaluate import EvalConfig, make_rollout
from train.normalization import NormStats
from train.synthetic import write_synthetic_shards


def test_demos_cut_to_the_contact_phase(tmp_path):
    # synthetic stages over 12 frames: 0 on frames 0-3, 1 on 4-7, 2 on 8-11; stamp's contact phase starts with 1
    # stage done, wipe_vase's with 2; episodes end after 12, 7 and 5 frames
    root = write_synthetic_shards(str(tmp_path / "demos"), tasks=("stamp", "wipe_vase"), episodes=3, horizon=12,
                                  n_stages=3, lengths=[12, 7, 5])
    full = DemoDataset(root, tactile_format="marker2d", extra_fields=("stage",))
    ds = DemoDataset(root, tactile_format="marker2d", extra_fields=("stage",),
                     select=contact_phase({"stamp": 1, "wipe_vase": 2}))
    np.testing.assert_array_equal(ds.length, [8, 3, 1, 4])  # wipe_vase's short episodes never get there
    np.testing.assert_array_equal(ds.data["task_id"], [0, 0, 0, 1])
    starts = [(0, 4), (1, 4), (2, 4), (3, 8)]  # (episode of the full set, first frame)
    for i, (e, t) in enumerate(starts):
        n = ds.length[i]
        np.testing.assert_array_equal(ds.data["state"][i, :n], full.data["state"][e, t:t + n])
        np.testing.assert_array_equal(ds.data["marker2d"][i, :n], full.data["marker2d"][e, t:t + n])
        np.testing.assert_array_equal(ds.data["instruction"][i], full.data["instruction"][e])
        assert (ds.data["stage"][i, :n] >= (1 if i < 3 else 2)).all()
    frames = np.concatenate([full.data["action"][e, t:t + ds.length[i]] for i, (e, t) in enumerate(starts)])
    np.testing.assert_allclose(ds.stats.action_mean, frames.mean(0), rtol=1e-5, atol=1e-6)  # contact-phase stats
    b = ds.sample(np.random.default_rng(0), 32, chunk=4, dual_stream=True)
    assert b["fast"]["tactile"]["marker2d"].shape == (32, 4, 63, 2)
    with pytest.raises(ValueError, match="stage"):
        DemoDataset(root, tactile_format=None, select=contact_phase({"stamp": 1}))


class ToyEnv:
    """A stand-in env of one counter: its scripted controller finishes sub-stage k at step 3 + 2 k."""

    horizon, stage_names, n_stages = 8, ("grasp", "stamp", "place"), 3

    def __init__(self, cfg):
        self.cfg = cfg
        self.spec = SimpleNamespace(name="stamp", contact_stage=1)
        self.controller = Controller(init=lambda s: {"n": jnp.zeros((), jnp.int32)},
                                     act=lambda c, s, touch: (jnp.full((14,), 0.5), {"n": c["n"] + 1}),
                                     nominal_touch=lambda c, s: jnp.zeros((4, 6)))

    def _state(self, t, key, success):
        cfg, s = self.cfg, self.cfg.image_size
        obs = {"images": jnp.full((3, s, s, 3), 0.5) * (t % 2), "instruction": jnp.arange(1, 9, dtype=jnp.int32),
               "state": jnp.full((14,), t, jnp.float32),
               "tactile": {"force6d": jnp.ones((4, 6)) * t, "marker2d": jnp.ones((4, 63, 2)) * t,
                           "vt_image": jnp.full((4, cfg.vt_image_size, cfg.vt_image_size, 3), 0.1) * t},
               "contact": (t >= 3).astype(jnp.float32), "privileged": jnp.zeros(8)}
        return State(data={"t": t}, obs=obs, success=success, stage=jnp.sum(success).astype(jnp.int32), params={},
                     task_state={}, reward=jnp.zeros(()), done=jnp.zeros((), bool),
                     info={"rng": key, "step": t, "target": jnp.zeros(14), "nonfinite_action": jnp.zeros((), bool)})

    def reset(self, key):
        return self._state(jnp.zeros((), jnp.int32), key, jnp.zeros(3, bool))

    def step(self, state, action):
        t = state.data["t"] + 1
        success = state.success | (t >= 3 + 2 * jnp.arange(3))
        return self._state(t, state.info["rng"], success)._replace(info={**state.info, "step": state.info["step"] + 1})


TINY = config.get("sim_small", slow_layers=1, expert_layers=1, chunk=4, slow_width=32, slow_heads=2, slow_kv_heads=2,
                  slow_head_dim=16, expert_width=32, expert_heads=2, expert_kv_heads=1, expert_head_dim=16,
                  tactile_hidden=32, time_embed_dim=16, max_text_tokens=8)


def test_grasped_start_runs_the_scripted_grasp_first():
    env = ToyEnv(TINY)
    s = jax.jit(jax.vmap(GraspedStart(env).reset))(jax.random.split(jax.random.key(0), 2))
    np.testing.assert_array_equal(s.data["t"], [3, 3])  # the first sub-stage (the grasp) is done at step 3
    np.testing.assert_array_equal(s.success, [[True, False, False]] * 2)
    np.testing.assert_array_equal(s.info["step"], [0, 0])  # the policy's horizon starts here
    capped = jax.jit(GraspedStart(env, max_steps=2).reset)(jax.random.key(0))
    assert int(capped.data["t"]) == 2 and int(capped.stage) == 0
    assert GraspedStart(env).horizon == env.horizon and GraspedStart(env).stage_names == env.stage_names
    with pytest.raises(ValueError, match="contact phase"):
        GraspedStart(SimpleNamespace(spec=SimpleNamespace(name="pick_place", contact_stage=None)))


@pytest.mark.parametrize("variant", ["VTLA", "RDP"])
def test_a_baseline_runs_closed_loop_from_the_grasped_start(variant):
    cfg = dataclasses.replace(TINY, variant=variant)
    stats = NormStats(*(np.zeros(14, np.float32) if i % 2 == 0 else np.ones(14, np.float32) for i in range(4)))
    rollout = make_rollout(GraspedStart(ToyEnv(cfg)), cfg, EvalConfig(episodes=2, batch=2, exec_steps=2), stats)
    params = policy.init_params(jax.random.key(0), cfg)
    keys = jax.random.split(jax.random.key(1), 2)
    reached, diag = rollout(params, keys, keys, jnp.float32(1.0))
    # the toy's sub-stages come with time: grasped at the start, the other two within the 8 policy steps
    np.testing.assert_array_equal(reached, [[True, True, True]] * 2)
    assert np.isfinite(np.asarray(diag["contact"])).all()


@pytest.mark.parametrize("variant", ["VTLA", "RDP"])
def test_a_baseline_trains_on_the_contact_phase_and_loads_back(tmp_path, variant):
    from train import sharding
    from train.config import TrainConfig
    from train.contact_phase import train_baseline
    from train.trainer import LoadedPolicy, load_policy
    root = write_synthetic_shards(str(tmp_path / "demos"), tasks=("stamp", "wipe_vase"), episodes=3, horizon=12,
                                  n_stages=3, lengths=[12, 7, 5])
    vanilla = dataclasses.replace(TINY, variant="Ex0", max_text_tokens=16)  # the synthetic instructions' length
    stats = NormStats(*(np.zeros(14, np.float32) if i % 2 == 0 else np.ones(14, np.float32) for i in range(4)))
    init = LoadedPolicy(params=policy.init_params(jax.random.key(3), vanilla), cfg=vanilla, stats=stats, meta={})
    out = str(tmp_path / f"baseline_{variant}")
    tcfg = TrainConfig(steps=2, batch_size=4, warmup_steps=0, log_every=1)
    train_baseline(out, variant, init, root, ("stamp", "wipe_vase"), tcfg, sharding.make_mesh(1), progress=False)
    lp = load_policy(out)
    assert lp.cfg.variant == variant and lp.meta["step"] == 2
    assert not np.allclose(lp.stats.action_mean, 0.0)  # the contact phase's own stats, not the init's
    if variant == "VTLA":  # started from the pretrained slow stream (the VLM stand-in), which it trains on
        with open(os.path.join(out, "config.json")) as f:
            fresh = json.load(f)["fresh_leaves"]
        assert fresh and not [n for n in fresh if n.startswith("slow/")]
    else:  # the PCA of the contact frames' markers, kept through training
        ds = DemoDataset(root, tactile_format="marker2d", extra_fields=("stage",),
                         select=contact_phase({"stamp": 1, "wipe_vase": 2}))
        valid = np.arange(ds.horizon)[None] < ds.length[:, None]
        np.testing.assert_allclose(lp.params["fixed"]["pca"]["mean"], ds.data["marker2d"][valid].reshape(
            int(valid.sum()), -1).mean(0), rtol=1e-5, atol=1e-6)
