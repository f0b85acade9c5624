"""The paper's seven tasks as registered gymnasium environments, and their short CLI names.

``import cerl_deploy.envs`` registers the ids below; :func:`make_env` takes either form::

    env = make_env("frozenlake-4x4", image_size=64)
    env = gymnasium.make("cerl/FrozenLake4x4-v0")
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym

from cerl_deploy.envs.base import CerlEnv, oracle_query
from cerl_deploy.errors import CerlError


@dataclass(frozen=True)
class Task:
    """A built-in task: its CLI name, gymnasium id, entry point and the paper's tree for it."""

    name: str
    env_id: str
    entry_point: str
    tree: str
    kwargs: tuple[tuple[str, Any], ...] = ()


TASKS: dict[str, Task] = {
    t.name: t
    for t in (
        Task("numberline", "cerl/NumberLine-v0", "cerl_deploy.envs.numberline:NumberLineEnv", "numberline.json"),
        Task("blackjack", "cerl/Blackjack-v0", "cerl_deploy.envs.blackjack:BlackjackEnv", "blackjack.json"),
        Task("ezpoints", "cerl/EZPoints-v0", "cerl_deploy.envs.ezpoints:EZPointsEnv", "ezpoints.json"),
        Task("frozenlake-4x4", "cerl/FrozenLake4x4-v0", "cerl_deploy.envs.frozenlake:RandomFrozenLakeEnv",
             "frozenlake.json", (("size", 4),)),
        Task("frozenlake-8x8", "cerl/FrozenLake8x8-v0", "cerl_deploy.envs.frozenlake:RandomFrozenLakeEnv",
             "frozenlake.json", (("size", 8),)),
        Task("babyai-goto", "cerl/BabyAIGoTo-v0", "cerl_deploy.envs.babyai:BabyAIOneObjectEnv",
             "babyai_goto.json", (("mission", "goto"),)),
        Task("babyai-pickup", "cerl/BabyAIPickUp-v0", "cerl_deploy.envs.babyai:BabyAIOneObjectEnv",
             "babyai_pickup.json", (("mission", "pickup"),)),
    )
}

# Registration block. The envs truncate themselves after `max_steps` (a constructor argument), so
# no TimeLimit wrapper is added here: minigrid's reward depends on the same number.
for _task in TASKS.values():
    if _task.env_id not in gym.registry:
        gym.register(id=_task.env_id, entry_point=_task.entry_point, kwargs=dict(_task.kwargs))


def get_task(name_or_id: str) -> Task:
    """Look a task up by CLI name (``frozenlake-4x4``) or gymnasium id (``cerl/FrozenLake4x4-v0``)."""
    for task in TASKS.values():
        if name_or_id in (task.name, task.env_id):
            return task
    raise CerlError(f"unknown environment {name_or_id!r}; built-in ones are {', '.join(TASKS)}")


def is_builtin(name_or_id: str) -> bool:
    """Whether ``name_or_id`` is a built-in task's CLI name or gymnasium id."""
    return any(name_or_id in (task.name, task.env_id) for task in TASKS.values())


def make_env(name_or_id: str, **kwargs: Any) -> CerlEnv:
    """Make a built-in env (unwrapped: the oracle and ``action_names`` are on it directly), or an
    own env (a gymnasium id or ``module:Class``) through :mod:`cerl_deploy.custom_env`."""
    if not is_builtin(name_or_id):
        from cerl_deploy.custom_env import make_custom_env

        return make_custom_env(name_or_id, **kwargs)  # type: ignore[return-value]
    env = gym.make(get_task(name_or_id).env_id, disable_env_checker=True, **kwargs)
    return env.unwrapped  # type: ignore[return-value]


__all__ = ["CerlEnv", "TASKS", "Task", "get_task", "is_builtin", "make_env", "oracle_query"]
