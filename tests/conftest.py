"""Shared test setup: CPU only, a persistent JAX compilation cache, small configs."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")

import envs_mjx  # noqa: E402,F401  (its import adds the XLA:CPU deadlock workaround before JAX starts)
