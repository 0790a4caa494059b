"""Grounding co-training (train/grounding.py): rendered scenes (envs_mjx/scenes.py) join the batches for the
privileged probe; the loss term is the probe's error on them; the perception rung (train/perception.py) runs."""
import json
import os
import sys

import jax
import numpy as np
import pytest

from train import policy, sharding
from train.config import TrainConfig
from train.dataset import DemoDataset, to_model_batch
from train.grounding import GroundingSource
from train.synthetic import write_synthetic_shards
from train.trainer import train_stage

sys.path.insert(0, os.path.dirname(__file__))
from tiny import TINY  # noqa: E402


def _fake_scenes(root, tasks=("stamp", "pick_place"), n=5, image_size=16, seed=0):
    rng = np.random.default_rng(seed)
    os.makedirs(root, exist_ok=True)
    for t in tasks:
        np.savez(os.path.join(root, f"{t}.npz"),
                 images=rng.integers(0, 256, (n, 3, image_size, image_size, 3), dtype=np.uint8),
                 instruction=rng.integers(1, 50, (n, 16)).astype(np.int32),
                 privileged=rng.normal(size=(n, 8)).astype(np.float32), state=np.zeros((n, 14), np.float32))
    with open(os.path.join(root, "manifest.json"), "w") as f:
        json.dump({"tasks": list(tasks), "scenes": n, "seed": seed, "image_size": image_size,
                   "files": {t: f"{t}.npz" for t in tasks}}, f)
    return root


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("g")
    demos = write_synthetic_shards(str(root / "demos"), episodes=3, horizon=10, image_size=16)
    return demos, _fake_scenes(str(root / "scenes"))


def test_grounding_loss_is_the_probe_error_on_the_scenes(data):
    demos, scenes = data
    cfg = policy.make_config("sim_small", "Ex0", aux_privileged=1.0, **TINY)
    ds = DemoDataset(demos, tactile_format=None, privileged=True)
    src = GroundingSource(scenes, ds.tasks, cfg.image_size)
    assert src.num_scenes == 10
    rng = np.random.default_rng(0)
    host = ds.sample(rng, 4, cfg.chunk, cfg.dual_stream)
    plain = to_model_batch(jax.tree.map(np.asarray, host))
    host["grounding"] = src.sample(rng, 3, ds.stats)
    batch = to_model_batch(jax.tree.map(np.asarray, host))
    assert batch["grounding"]["slow"]["images"].dtype == np.float32  # converted like the demo images
    params = policy.init_params(jax.random.PRNGKey(0), cfg)
    key = jax.random.PRNGKey(1)
    loss = jax.jit(lambda p, b: policy.loss(p, b, key, cfg))  # jitted: the eager path re-checks every input
    (total, m), grads = jax.jit(jax.value_and_grad(lambda p, b: policy.loss(p, b, key, cfg), has_aux=True))(params, batch)
    total0, m0 = loss(params, plain)
    g = batch["grounding"]
    tokens, mask = policy.model.slow_tokens(params["slow"], g["slow"], cfg)
    want = policy.model.probe_loss(policy.model.privileged_probe(params["privileged_probe"], tokens, mask), g["target"])
    np.testing.assert_allclose(m["grounding_loss"], want, rtol=1e-5)
    np.testing.assert_allclose(total, total0 + want, rtol=1e-5)
    assert "grounding_loss" not in m0
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(grads))
    assert np.abs(grads["privileged_probe"]["query"]).max() > 0


def test_stage_cotrains_and_checks_its_inputs(data, tmp_path):
    demos, scenes = data
    cfg = policy.make_config("sim_small", "Ex0", aux_privileged=1.0, **TINY)
    ds = DemoDataset(demos, tactile_format=None, privileged=True)
    tcfg = TrainConfig(steps=2, batch_size=2, log_every=1, grounding_batch=2)
    out = str(tmp_path / "run")
    train_stage(out, cfg, tcfg, ds, sharding.make_mesh(1), progress=False,
                grounding=GroundingSource(scenes, ds.tasks, cfg.image_size))
    rows = [json.loads(line) for line in open(os.path.join(out, "metrics.jsonl"))]
    assert any("grounding_loss" in r and np.isfinite(r["grounding_loss"]) for r in rows)
    with pytest.raises(ValueError, match="needs a scenes source"):
        train_stage(str(tmp_path / "b"), cfg, tcfg, ds, sharding.make_mesh(1), progress=False)
    with pytest.raises(ValueError, match="32 px"):
        GroundingSource(_fake_scenes(str(tmp_path / "s32"), image_size=32), ds.tasks, 16)


def test_perception_rung_runs_and_reports_both_sets(data):
    from envs_mjx.scenes import load_scenes
    from train.perception import demo_frames, run
    demos, scenes = data
    cfg = policy.make_config("sim_small", "Ex0", aux_privileged=1.0, **TINY)
    train = demo_frames(DemoDataset(demos, tactile_format=None, privileged=True))
    assert train["images"].shape[0] == 6 * 10  # every valid frame of the 2 x 3 episodes
    rows = run(cfg, train, {"heldout_start": load_scenes(scenes)}, steps=3, batch=4, eval_every=2, eval_frames=8,
               progress=False)
    assert [r["step"] for r in rows] == [0, 2, 3]
    assert all(np.isfinite(r["heldout_start_object_mm"]) and np.isfinite(r["train_goal_mm"]) for r in rows)


def test_scene_i_is_the_reset_of_its_key(monkeypatch):
    """Chunking and the key scheme, on a stand-in env whose reset writes its key into the observation (the real
    envs' reset and render are tested in test_envs_*; compiling one here would cost a minute of CI)."""
    import types

    import jax.numpy as jnp

    import envs_mjx
    import envs_mjx.tasks as tasks_lib
    from envs_mjx.scenes import render_scenes

    def reset(key):
        k = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
        v = jax.random.uniform(key, (8,))
        return types.SimpleNamespace(obs={"images": jnp.broadcast_to(v[0], (3, 4, 4, 3)),
                                          "instruction": jnp.broadcast_to(k[-1].astype(jnp.int32), (16,)),
                                          "privileged": v, "state": jnp.zeros(14)})
    monkeypatch.setattr(envs_mjx, "make", lambda task, image_size: types.SimpleNamespace(reset=reset))
    got = render_scenes("pick_place", 5, seed=5, image_size=4, chunk=2, progress=False)
    assert got["images"].shape == (5, 3, 4, 4, 3) and got["images"].dtype == np.uint8
    base = jax.random.fold_in(jax.random.PRNGKey(5), tasks_lib.task_id("pick_place"))
    for i in range(5):
        want = reset(jax.random.fold_in(base, i)).obs
        np.testing.assert_allclose(got["privileged"][i], want["privileged"], rtol=1e-6)
        np.testing.assert_array_equal(got["instruction"][i], want["instruction"])
    with pytest.raises(ValueError, match="n=0"):
        render_scenes("pick_place", 0, seed=5)


def test_trajectory_scenes_are_the_scripted_episode_at_a_random_step(monkeypatch):
    """`along="trajectory"`: scene i is the frame of the scripted episode from reset i at the step drawn from its
    own key, on a stand-in env whose observation counts the steps (the real rollout is tested in test_envs_*)."""
    import types
    import typing

    import jax.numpy as jnp

    import envs_mjx
    import envs_mjx.tasks as tasks_lib
    from envs_mjx.scenes import render_scenes

    def obs(step, layout):
        return {"images": jnp.broadcast_to(layout, (3, 4, 4, 3)), "instruction": jnp.zeros(16, jnp.int32),
                "privileged": jnp.stack([step, layout] + [jnp.float32(0)] * 6), "state": jnp.zeros(14),
                "tactile": {"force6d": jnp.zeros((2, 6))}}

    class State(typing.NamedTuple):
        obs: dict

    def reset(key):
        return State(obs(jnp.float32(0), jax.random.uniform(key)))

    def step(state, action):
        p = state.obs["privileged"]
        return State(obs(p[0] + 1, p[1]))

    ctl = types.SimpleNamespace(init=lambda s: jnp.zeros(()), act=lambda c, s, touch: (jnp.zeros(14), c))
    env = types.SimpleNamespace(reset=reset, step=step, controller=ctl, horizon=50)
    monkeypatch.setattr(envs_mjx, "make", lambda task, image_size: env)
    got = render_scenes("stamp", 6, seed=3, image_size=4, chunk=4, progress=False, along="trajectory", horizon=20)
    base = jax.random.fold_in(jax.random.PRNGKey(3), tasks_lib.task_id("stamp"))
    times = got["privileged"][:, 0]
    for i in range(6):
        key = jax.random.fold_in(base, i)
        assert times[i] == int(jax.random.randint(jax.random.fold_in(key, 1), (), 0, 20))
        np.testing.assert_allclose(got["privileged"][i, 1], reset(key).obs["privileged"][1], rtol=1e-6)
    assert len(set(times.tolist())) > 1 and times.max() < 20
    with pytest.raises(ValueError, match="along="):
        render_scenes("stamp", 2, seed=3, along="middle")


def test_approach_pose_places_the_reaching_grippers_near_their_targets():
    import jax.numpy as jnp

    from envs_mjx.scenes import APPROACH_XY, APPROACH_YAW, APPROACH_Z, approach_pose
    home = jnp.asarray(np.arange(12, dtype=np.float32).reshape(2, 6) / 10)
    yaw = 0.7
    one = jnp.asarray([0.1, -0.2, 0.05, np.cos(yaw), np.sin(yaw), 0.3, 0.3, 0.0], jnp.float32)
    two = jnp.asarray([0.1, -0.2, 0.05, -0.1, 0.25, 0.08, 0.0, 0.0], jnp.float32)
    for i in range(20):
        key = jax.random.PRNGKey(i)
        p = np.asarray(approach_pose(home, one, False, key))
        np.testing.assert_array_equal(p[0], home[0])  # one-arm tasks: the left arm stays home
        d = p[1, :3] - np.asarray(one[:3])
        assert np.all(np.abs(d[:2]) <= APPROACH_XY + 1e-6) and APPROACH_Z[0] - 1e-6 <= d[2] <= APPROACH_Z[1] + 1e-6
        assert abs(p[1, 5] - yaw) <= APPROACH_YAW + 1e-6
        np.testing.assert_array_equal(p[1, 3:5], home[1, 3:5])  # roll and pitch as at home
        q = np.asarray(approach_pose(home, two, True, key))
        for arm, target in ((0, two[0:3]), (1, two[3:6])):
            d = q[arm, :3] - np.asarray(target)
            assert np.all(np.abs(d[:2]) <= APPROACH_XY + 1e-6) and APPROACH_Z[0] - 1e-6 <= d[2] <= APPROACH_Z[1] + 1e-6
            assert abs(q[arm, 5] - home[arm, 5]) <= APPROACH_YAW + 1e-6
    a, b = (np.asarray(approach_pose(home, one, False, jax.random.PRNGKey(k))) for k in (0, 1))
    assert not np.allclose(a, b)


def test_approach_scenes_observe_the_reset_scene_with_the_grippers_placed(monkeypatch):
    """`along="approach"`: the observation is the env's `posed_observation` of reset i at `approach_pose`'s pose."""
    import types
    import typing

    import jax.numpy as jnp

    import envs_mjx
    from envs_mjx.scenes import approach_pose, render_scenes, scene_key

    class State(typing.NamedTuple):
        obs: dict

    def reset(key):
        v = jax.random.uniform(key, (8,))
        return State({"images": jnp.zeros((3, 4, 4, 3)), "instruction": jnp.zeros(16, jnp.int32), "privileged": v,
                      "state": jnp.zeros(14)})

    def posed_observation(state, pose, key):  # writes the pose it was given into the state
        return {**state.obs, "state": jnp.concatenate([pose.reshape(-1), jnp.zeros(2)])}

    env = types.SimpleNamespace(reset=reset, posed_observation=posed_observation,
                                spec=types.SimpleNamespace(two_arms=False))
    monkeypatch.setattr(envs_mjx, "make", lambda task, image_size: env)
    got = render_scenes("pick_place", 3, seed=4, image_size=4, chunk=2, progress=False, along="approach")
    for i in range(3):
        key = scene_key(4, "pick_place", i)
        want = approach_pose(jnp.zeros((2, 6)), reset(key).obs["privileged"], False, jax.random.fold_in(key, 2))
        np.testing.assert_allclose(got["state"][i, :12], np.asarray(want).reshape(-1), rtol=1e-6, atol=1e-7)
    mixed = render_scenes("pick_place", 3, seed=4, image_size=4, chunk=2, progress=False, along="mixed")
    np.testing.assert_array_equal(mixed["state"][[0, 2]], 0.0)  # even scenes: the reset's own state
    np.testing.assert_array_equal(mixed["state"][1], got["state"][1])  # odd ones: the approach's
    np.testing.assert_array_equal(mixed["privileged"], got["privileged"])


def test_merge_scenes_points_at_the_task_files(tmp_path):
    from envs_mjx.scenes import is_scenes, load_scenes, merge_scenes
    a = _fake_scenes(str(tmp_path / "a"), tasks=("stamp",), seed=1)
    b = _fake_scenes(str(tmp_path / "b"), tasks=("pick_place",), seed=2)
    merge_scenes([a, b], str(tmp_path / "m"))
    assert is_scenes(str(tmp_path / "m")) and not is_scenes(write_synthetic_shards(str(tmp_path / "d"), episodes=1,
                                                                                    horizon=4, image_size=16))
    got = load_scenes(str(tmp_path / "m"), ["pick_place", "stamp"])
    want = [load_scenes(b), load_scenes(a)]
    for k in got:
        np.testing.assert_array_equal(got[k], np.concatenate([w[k] for w in want]))
    with pytest.raises(ValueError, match="more than one"):
        merge_scenes([a, a], str(tmp_path / "m2"))
    with pytest.raises(ValueError, match="lack tasks"):
        load_scenes(a, ["open_drawer"])


def test_scenes_default_to_half_the_batch_and_never_zero(data, tmp_path):
    from train.main import _tcfg, parse_args
    demos, scenes = data
    for batch, want in ((8, 4), (1, 1)):
        args = parse_args(["pretrain", "--run", str(tmp_path / "r"), "--demos", demos, "--tasks", "stamp",
                           "--scenes", scenes, "--batch", str(batch)])
        assert _tcfg(args, "pretrain", None).grounding_batch == want


def test_grounding_scenes_are_not_the_eval_episodes():
    """The shipped checkpoint's grounding scenes (envs_mjx.scenes --seed 1000) and the eval's episodes (eval seed
    1000) share a seed: their reset keys, and the layout keys drawn from them, must still differ for every task."""
    import jax

    from envs_mjx.scenes import scene_key
    from envs_mjx.tasks import TASK_NAMES
    from train.evaluate import episode_keys, task_salt

    layout = jax.vmap(lambda k: jax.random.split(k, 3)[0])  # the key `Env.episode_params` samples the layout from
    for task in TASK_NAMES:
        scenes = np.asarray(jax.vmap(lambda i: scene_key(1000, task, i))(np.arange(4096)))
        (_, resets), = episode_keys(1000, task_salt(task), 256, 256)
        for a, b in ((scenes, np.asarray(resets)), (np.asarray(layout(scenes)), np.asarray(layout(resets)))):
            assert not {tuple(x) for x in a} & {tuple(x) for x in b}, task
