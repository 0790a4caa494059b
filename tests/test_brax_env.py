"""Our tasks under Brax's Env API: shapes through Brax's training wrappers, the action mapping, the
registry, a few steps of Brax's PPO on one task, and no warp notice on import."""
import json
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
# Brax's PPO compiles three MJX programs (two resets, one training epoch); without LLVM's expensive
# passes they compile in about half the time and run fast enough for a handful of steps.
FAST_COMPILE = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"


def ppo_smoke() -> dict:
    """A few PPO iterations on `stamp` with tiny settings; returns the last training metrics."""
    import functools

    import numpy as np
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as ppo

    from envs_mjx import brax_env

    brax_env.restore_device_put_replicated()
    env = brax_env.BraxTask("stamp")
    seen = []
    network = functools.partial(ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=(16,),
                                value_hidden_layer_sizes=(16,))
    make_policy, params, _ = ppo.train(
        env, num_timesteps=80, episode_length=10, num_envs=4, batch_size=4, num_minibatches=2, unroll_length=5,
        num_updates_per_batch=1, run_evals=False, num_evals=0, num_eval_envs=4, use_pmap_on_reset=False, seed=0,
        network_factory=network, log_training_metrics=True, training_metrics_steps=40,
        progress_fn=lambda step, m: seen.append((int(step), {k: float(v) for k, v in m.items()})))
    step, metrics = seen[-1]
    leaves = [np.asarray(x) for x in __import__("jax").tree.leaves(params)]
    return {"step": step, "metrics": metrics, "params_finite": bool(all(np.isfinite(x).all() for x in leaves))}


def test_brax_training_wrappers_see_our_shapes():
    import jax
    import jax.numpy as jnp
    from brax.envs import training as brax_training

    import envs_mjx
    from envs_mjx import brax_env

    env = brax_env.BraxTask("pick_place")
    assert (env.observation_size, env.action_size, env.backend, env.horizon) == (brax_env.OBS_DIM, 14, "mjx", envs_mjx.tasks.get("pick_place").horizon)
    wrapped = brax_training.wrap(env, episode_length=5)  # vmap, episode length, auto-reset
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    s = jax.eval_shape(wrapped.reset, keys)
    s1 = jax.eval_shape(wrapped.step, s, jax.ShapeDtypeStruct((3, 14), jnp.float32))
    assert s1.obs.shape == (3, brax_env.OBS_DIM) and s1.reward.shape == (3,) and s1.done.shape == (3,)
    assert {"steps", "truncation", "episode_metrics", "first_obs"} <= set(s1.info)
    assert set(s1.metrics) == {"stage", "success", "contact", "nonfinite_action"}
    assert s1.pipeline_state.success.shape == (3, env.env.n_stages)

    vision = brax_env.BraxTask("stamp", obs="vision")
    assert vision.observation_size == {"pixels/head": (32, 32, 3), "pixels/left_wrist": (32, 32, 3),
                                       "pixels/right_wrist": (32, 32, 3), "state": (brax_env.OBS_DIM,)}
    raw = brax_env.BraxTask("stamp", obs="raw", action="absolute", reward="stage")
    assert raw.observation_size["tactile"]["marker2d"] == (4, 63, 2)


def test_delta_actions_move_the_last_target_and_grip_is_absolute():
    import jax.numpy as jnp
    import numpy as np

    from envs_mjx import brax_env
    from envs_mjx.env import HOME_ACTION

    env = brax_env.BraxTask("stamp", pos_step=0.01, angle_step=0.1)

    class S:  # the one field `target` reads
        info = {"target": jnp.asarray(HOME_ACTION)}

    a = np.zeros(14, np.float32)
    a[0], a[3], a[6], a[13] = 1.0, -0.5, 1.0, -1.0
    t = np.asarray(env.target(S, jnp.asarray(a * 3)))  # clipped to [-1, 1] first
    want = HOME_ACTION.copy()
    want[0] += 0.01
    want[3] -= 0.1
    want[6], want[13] = 1.0, 0.0
    np.testing.assert_allclose(t, want, atol=1e-6)
    absolute = brax_env.BraxTask("stamp", action="absolute")
    np.testing.assert_array_equal(np.asarray(absolute.target(S, jnp.asarray(a))), a)


def test_every_task_registers_with_brax():
    import brax.envs
    import pytest

    from envs_mjx import brax_env

    names = brax_env.register()
    assert names == [f"atvla_{t}" for t in ("stamp", "wipe_vase", "unscrew_lid", "unzip_bag", "pick_place",
                                            "open_drawer")]
    env = brax.envs.get_environment("atvla_open_drawer", reward="stage")
    assert isinstance(env, brax_env.BraxTask) and env.task == "open_drawer" and env.reward_mode == "stage"
    with pytest.raises(ValueError, match="obs='pixels'"):
        brax_env.BraxTask("stamp", obs="pixels")


def test_a_few_steps_of_brax_ppo_run_on_a_task():
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} {FAST_COMPILE}"}
    out = subprocess.run([sys.executable, __file__], cwd=ROOT, env=env, capture_output=True, text=True, timeout=540)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    m = result["metrics"]
    assert result["step"] == 80 and result["params_finite"]
    assert m["episode/length"] == 10.0 and m["episode/nonfinite_action"] == 0.0
    assert all(abs(v) < 1e6 for v in m.values()), m
    assert "Failed to import warp" not in out.stderr  # envs_mjx imports mujoco.mjx before brax does


def test_importing_envs_mjx_prints_no_warp_notice_but_other_lines_pass():
    import io
    from contextlib import redirect_stderr

    from envs_mjx import quiet_imports

    err = io.StringIO()
    with redirect_stderr(err):
        with quiet_imports.without_missing_warp_notice():
            print("Failed to import warp: No module named 'warp'")
            print("Failed to import mujoco_warp: No module named 'warp'")
            print("Failed to import warp: CUDA driver version is insufficient")
    assert err.getvalue() == "Failed to import warp: CUDA driver version is insufficient\n"
    out = subprocess.run([sys.executable, "-c", "import envs_mjx"], cwd=ROOT, capture_output=True, text=True,
                         env={**os.environ, "JAX_PLATFORMS": "cpu"}, timeout=120)
    assert out.returncode == 0 and "warp" not in out.stdout + out.stderr, out.stderr


if __name__ == "__main__":  # the PPO run, in its own process (its XLA flags must precede JAX's backend)
    print(json.dumps(ppo_smoke()))
