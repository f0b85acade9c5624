"""The registry's tasks as registered gymnasium environments (needs the ``[tasks]`` extra).

``import cerl_deploy.tasks.make`` registers the ids of :data:`~cerl_deploy.tasks.registry.TASKS`;
:func:`make_env` takes either form::

    env = make_env("frozenlake-4x4", image_size=64)
    env = gymnasium.make("cerl/FrozenLake4x4-v0")
"""

from __future__ import annotations

from typing import Any

from cerl_deploy.extras import require

require("tasks", "cerl_deploy.tasks.make")

import gymnasium as gym  # noqa: E402

from cerl_deploy.tasks.base import CerlEnv  # noqa: E402
from cerl_deploy.tasks.registry import TASKS, get_task, is_builtin  # noqa: E402

# Registration block. The envs truncate themselves after `max_steps` (a constructor argument), so
# no TimeLimit wrapper is added here: minigrid's reward depends on the same number.
for _task in TASKS.values():
    if _task.env_id not in gym.registry:
        gym.register(id=_task.env_id, entry_point=_task.entry_point, kwargs=dict(_task.kwargs))


def make_env(name_or_id: str, **kwargs: Any) -> CerlEnv:
    """Make a built-in env (unwrapped: the oracle and ``action_names`` are on it directly), or an
    own env (a gymnasium id or ``module:Class``) through :mod:`cerl_deploy.tasks.custom_env`."""
    if not is_builtin(name_or_id):
        from cerl_deploy.tasks.custom_env import make_custom_env

        return make_custom_env(name_or_id, **kwargs)  # type: ignore[return-value]
    env = gym.make(get_task(name_or_id).env_id, disable_env_checker=True, **kwargs)
    return env.unwrapped  # type: ignore[return-value]
