"""Tasks: one module per task, and the registry that `collect --task` reads.

A task (`Task`) is a small declarative record: initial state, termination, behaviour policy,
view and probe targets (dm_control's suite: tasks differ in a few lines over one physics).
`TASKS` lists them by name; `get_task` looks one up; `task_of` reads a dataset's task from its
attributes (a dataset written before tasks existed is the standard task).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

from latentbench.errors import UsageError
from latentbench.presets import PRESETS
from latentbench.tasks.base import Task
from latentbench.tasks.distractors import DISTRACTORS
from latentbench.tasks.dropout import DROPOUT
from latentbench.tasks.noise import NOISE
from latentbench.tasks.standard import STANDARD
from latentbench.tasks.swingup import SWINGUP

__all__ = ["Task", "TASKS", "DEFAULT_TASK", "get_task", "task_of", "preset_of_dataset"]

TASKS: Mapping[str, Task] = MappingProxyType(
    {t.name: t for t in (STANDARD, SWINGUP, DROPOUT, NOISE, DISTRACTORS)}
)
DEFAULT_TASK = STANDARD.name


def get_task(name: str) -> Task:
    """The task called `name` (UsageError listing the known ones)."""
    try:
        return TASKS[name]
    except (KeyError, TypeError):
        raise UsageError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}") from None


def _collect_config(attrs: Mapping[str, Any]) -> dict[str, Any]:
    cfg = attrs.get("collect_config")
    if isinstance(cfg, str):
        try:
            cfg = json.loads(cfg)
        except json.JSONDecodeError:
            return {}
    return cfg if isinstance(cfg, dict) else {}


def task_of(attrs: Mapping[str, Any]) -> Task:
    """The task of a dataset from its attributes (`collect_config["task"]`; standard if none)."""
    return get_task(str(_collect_config(attrs).get("task", DEFAULT_TASK)))


def preset_of_dataset(attrs: Mapping[str, Any]) -> str | None:
    """The preset whose size (episodes, max_steps) for the dataset's task the dataset has.

    Returns None for custom sizes or attributes that do not parse.
    """
    cfg = _collect_config(attrs)
    try:
        task = get_task(str(cfg.get("task", DEFAULT_TASK)))
        size = (int(cfg["episodes"]), int(cfg["max_steps"]))
    except (UsageError, KeyError, TypeError, ValueError):
        return None
    names = []
    for preset in PRESETS:
        c = task.collect_config(preset)
        if (c.episodes, c.max_steps) == size:
            names.append(preset)
    return names[0] if len(names) == 1 else None
