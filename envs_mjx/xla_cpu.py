"""A workaround for an XLA:CPU runtime deadlock that batched MJX steps hit on this jaxlib.

With jax/jaxlib 0.10.2 on a 2-core CPU, a jitted, vmapped `Env.step` (or a whole scripted
episode) over 64 envs never returns: `block_until_ready` waits forever while every XLA worker
thread sits idle (gdb: all in `Eigen::ThreadPool::WaitForWork`). 8 and 32 envs run fine. It
hung in 6 of 6 tries (stamp, 64 envs) and ran in 2 of 2 with
`--xla_cpu_enable_concurrency_optimized_scheduler=false`, which only changes the order XLA:CPU
schedules independent thunks in. `apply()` adds that flag to `XLA_FLAGS` unless the user set it
(or set `ENVS_MJX_NO_XLA_WORKAROUND=1`, for a jaxlib that no longer knows the flag); it must run
before JAX creates its CPU backend, so `envs_mjx` calls it on import.
"""
from __future__ import annotations

import os
import sys
import warnings

FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"


def apply() -> bool:
  """Add `FLAG` to `XLA_FLAGS` (idempotent). Returns whether the flag is in effect."""
  flags = os.environ.get("XLA_FLAGS", "")
  if os.environ.get("ENVS_MJX_NO_XLA_WORKAROUND") == "1":
    return False
  if "xla_cpu_enable_concurrency_optimized_scheduler" in flags:
    return FLAG in flags.split()
  bridge = sys.modules.get("jax._src.xla_bridge")
  if bridge is not None and getattr(bridge, "_backends", None):
    warnings.warn("envs_mjx was imported after JAX initialised its backends, so the XLA:CPU "
                  f"deadlock workaround is not in effect; set XLA_FLAGS={FLAG} to apply it "
                  "(see envs_mjx/xla_cpu.py)", RuntimeWarning, stacklevel=3)
    return False
  os.environ["XLA_FLAGS"] = f"{flags} {FLAG}".strip()
  return True
