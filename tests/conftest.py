"""Shared test setup: CPU only, a persistent JAX compilation cache, small configs."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")

import envs_mjx  # noqa: E402,F401  (its import adds the XLA:CPU deadlock workaround before JAX starts)

# Longest files first. CI runs `-n 2 --dist loadfile --no-loadscope-reorder`: each worker takes the next whole file
# as it frees up, in collection order, so starting with the files that compile the most physics keeps one worker
# from being left with a long file at the end (longest-processing-time-first). The order is from
# `--durations=0` on 2026-12-21 (summed per file); files not named here run after these, in their usual order.
HEAVY_FIRST = (
    "test_envs_tasks_b.py",      # three bimanual tasks' scripted episodes, one compile each
    "test_train_e2e.py",         # pretrain -> fine-tune -> closed-loop eval in MJX
    "test_replay.py",            # scripted demos, then their replay: two physics programs
    "test_brax_env.py",          # Brax's PPO on a task
    "test_envs_pick_place.py",   # 32 scripted episodes
    "test_envs_stamp.py",
    "test_grounding.py",
    "test_paper_baselines.py",
    "test_sampler_distillation.py",
    "test_augment_ema.py",
    "test_model_options.py",
    "test_train_parallel.py",
    "test_paper_contact_phase.py",
    "test_envs_core.py",
    "test_bad_input_training.py",
    "test_model_training.py",
    "test_train_resume.py",
    "test_bad_input_env.py",
    "test_tactile.py",
    "test_envs_open_drawer.py",
)


def pytest_collection_modifyitems(config, items):
  rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
  items.sort(key=lambda item: rank.get(os.path.basename(str(item.fspath)), len(rank)))  # stable: the rest keep order
