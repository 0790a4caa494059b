"""Registry of tasks: each module defines `SPEC: envs_mjx.task.TaskSpec`."""
from __future__ import annotations

import importlib

from envs_mjx.task import TaskSpec

# Registry order = task_id in generated data.
TASK_NAMES = ("stamp", "wipe_vase", "unscrew_lid", "unzip_bag", "pick_place", "open_drawer")
_REGISTRY: dict[str, TaskSpec] = {
    _name: importlib.import_module(f"envs_mjx.tasks.{_name}").SPEC for _name in TASK_NAMES}


def names() -> tuple[str, ...]:
  """Registered task names, in task_id order."""
  return TASK_NAMES


def get(name: str) -> TaskSpec:
  if name not in _REGISTRY:
    raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(names())}")
  return _REGISTRY[name]


def task_id(name: str) -> int:
  return TASK_NAMES.index(name)


def physics_key(name: str | None) -> dict:
  """{"physics": N} when the task's physics has been revised (`TaskSpec.physics` = N > 0), else {} (and for no
  task): what a result's cache key adds, so that a revision gives the task's results new keys (the old ones were
  measured on other rollouts) and every other task's keys stay as they were."""
  n = get(name).physics if name else 0
  return {"physics": n} if n else {}


class _CallableModule(type(importlib)):
  """Lets `envs_mjx.tasks()` list the names while `envs_mjx.tasks` is also this package."""

  def __call__(self) -> tuple[str, ...]:
    return names()


import sys as _sys  # noqa: E402

_sys.modules[__name__].__class__ = _CallableModule
