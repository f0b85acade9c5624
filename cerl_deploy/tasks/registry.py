"""The built-in tasks: one line each. Adding a task = one folder under ``cerl_deploy/tasks/`` and
one line in :data:`TASKS`.

A task folder holds ``env.py`` (a :class:`~cerl_deploy.tasks.base.CerlEnv` subclass), its tree
JSON, its VLM prompt and ``task.json`` (the per-task training values, keyed by task name, then by
profile). Those files are package data, read with :mod:`importlib.resources`, so every command
finds them from any install. This module is plain data: importing it needs no extra.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

from cerl_deploy.errors import CerlError

PACKAGE = "cerl_deploy.tasks"


@dataclass(frozen=True)
class TaskValues:
    """A task's per-profile training values (Table 5 for ``paper``), read from its ``task.json``."""

    budget: int
    """Expert labels bought by default."""
    dagger_quota: int
    """Labels per DAgger round."""
    rl_iterations: int
    """PPO iterations."""


@dataclass(frozen=True)
class Task:
    """A built-in task: its CLI name, gymnasium id, folder, env class, tree and prompt files."""

    name: str
    """CLI name, e.g. ``frozenlake-4x4``."""
    env_id: str
    """Registered gymnasium id, e.g. ``cerl/FrozenLake4x4-v0``."""
    folder: str
    """Subpackage of ``cerl_deploy.tasks`` holding ``env.py``, the tree, the prompt, ``task.json``."""
    env_class: str
    """Class name in the folder's ``env.py``."""
    tree: str = "tree.json"
    """The paper's tree for the task, a file in the folder."""
    prompt: str = "prompt.txt"
    """The paper's VLM prompt template, a file in the folder."""
    kwargs: tuple[tuple[str, Any], ...] = ()
    """Constructor arguments that make this task out of the folder's env (e.g. the lake size)."""

    @property
    def package(self) -> str:
        return f"{PACKAGE}.{self.folder}"

    @property
    def entry_point(self) -> str:
        return f"{self.package}.env:{self.env_class}"

    def file(self, name: str) -> Path:
        """A file of the task's folder (installed as package data)."""
        return Path(str(resources.files(self.package).joinpath(name)))

    @property
    def tree_file(self) -> Path:
        return self.file(self.tree)

    def prompt_template(self) -> str:
        return self.file(self.prompt).read_text(encoding="utf-8")

    def values(self, profile: str) -> TaskValues:
        """The task's training values under a profile (``paper`` or ``cpu``)."""
        by_profile = _task_json(self.package)[self.name]
        if profile not in by_profile:
            raise CerlError(f"{self.file('task.json')}: $.{self.name}: no values for profile {profile!r}")
        return TaskValues(**by_profile[profile])


@lru_cache(maxsize=None)
def _task_json(package: str) -> dict[str, Any]:
    return json.loads(resources.files(package).joinpath("task.json").read_text(encoding="utf-8"))


TASKS: dict[str, Task] = {
    t.name: t
    for t in (
        Task("numberline", "cerl/NumberLine-v0", "numberline", "NumberLineEnv"),
        Task("blackjack", "cerl/Blackjack-v0", "blackjack", "BlackjackEnv"),
        Task("ezpoints", "cerl/EZPoints-v0", "ezpoints", "EZPointsEnv"),
        Task("frozenlake-4x4", "cerl/FrozenLake4x4-v0", "frozenlake", "RandomFrozenLakeEnv", kwargs=(("size", 4),)),
        Task("frozenlake-8x8", "cerl/FrozenLake8x8-v0", "frozenlake", "RandomFrozenLakeEnv", kwargs=(("size", 8),)),
        Task("babyai-goto", "cerl/BabyAIGoTo-v0", "babyai", "BabyAIOneObjectEnv", "goto.json", "goto.txt",
             (("mission", "goto"),)),
        Task("babyai-pickup", "cerl/BabyAIPickUp-v0", "babyai", "BabyAIOneObjectEnv", "pickup.json", "pickup.txt",
             (("mission", "pickup"),)),
    )
}


def get_task(name_or_id: str) -> Task:
    """Look a task up by CLI name (``frozenlake-4x4``) or gymnasium id (``cerl/FrozenLake4x4-v0``)."""
    for task in TASKS.values():
        if name_or_id in (task.name, task.env_id):
            return task
    raise CerlError(f"unknown environment {name_or_id!r}; built-in ones are {', '.join(TASKS)}")


OWN_TASK_VALUES = {"cpu": TaskValues(budget=3000, dagger_quota=300, rl_iterations=80),
                   "paper": TaskValues(budget=10000, dagger_quota=1000, rl_iterations=500)}
"""The values of an own task (an env that is not built in, or recorded frames): those of the
paper's larger tasks (Table 5), per profile; every one can be set on the command line."""


def task_values(name_or_id: str, profile: str) -> TaskValues:
    """A task's per-profile training values: its ``task.json``, or :data:`OWN_TASK_VALUES`."""
    if is_builtin(name_or_id):
        return get_task(name_or_id).values(profile)
    try:
        return OWN_TASK_VALUES[profile]
    except KeyError:
        raise CerlError(f"unknown profile {profile!r}; expected one of {', '.join(OWN_TASK_VALUES)}") from None


def is_builtin(name_or_id: str) -> bool:
    """Whether ``name_or_id`` is a built-in task's CLI name or gymnasium id (else an own env)."""
    return any(name_or_id in (task.name, task.env_id) for task in TASKS.values())
