"""Importing `mujoco.mjx` without its notice that the optional GPU backend warp is not installed.

`mujoco.mjx` probes for warp on import and `print`s "Failed to import warp: No module named 'warp'" and
"Failed to import mujoco_warp: No module named 'warp'" when it is absent, which is the normal case on a
CPU machine. `without_missing_warp_notice()` captures what the import prints, drops exactly those two
lines and passes every other line on to stderr (a warp that is installed but fails to load, say on a
CUDA error, still speaks). Any import that first loads `mujoco.mjx` (brax does) can use it.
"""
from __future__ import annotations

import contextlib
import io
import re
import sys

MISSING_WARP = re.compile(r"^Failed to import (warp|mujoco_warp): No module named 'warp'$")


@contextlib.contextmanager
def without_missing_warp_notice():
  """Capture stdout for the block; re-emit on stderr every line but the missing-warp notices."""
  buf = io.StringIO()
  try:
    with contextlib.redirect_stdout(buf):
      yield
  finally:
    kept = [line for line in buf.getvalue().splitlines() if not MISSING_WARP.match(line.strip())]
    if kept:
      print("\n".join(kept), file=sys.stderr)
