"""The paper's seven tasks, one folder each, and their registry.

Each folder (``numberline/``, ``blackjack/``, ``ezpoints/``, ``frozenlake/``, ``babyai/``) holds
the env (``env.py``), the paper's tree, its VLM prompt and its training values (``task.json``);
:mod:`~cerl_deploy.tasks.registry` lists the tasks, one line each. The registry is plain data; the
envs, :func:`make_env` and the episode harness (:mod:`~cerl_deploy.tasks.episodes`) need the
``[tasks]`` extra (gymnasium, minigrid, pillow), which a missing one names in one line.
"""

from __future__ import annotations

from typing import Any

from cerl_deploy.tasks.registry import TASKS, Task, TaskValues, get_task, is_builtin


def make_env(name_or_id: str, **kwargs: Any):
    """Make a built-in env by CLI name or gymnasium id (see :func:`cerl_deploy.tasks.make.make_env`)."""
    from cerl_deploy.extras import require

    require("tasks", f"the {name_or_id} environment")
    from cerl_deploy.tasks.make import make_env as make

    return make(name_or_id, **kwargs)


def vlm_template(task: str, vlm: Any = None) -> str:
    """The VLM prompt for ``task``: the template file of the VLM settings (``--vlm-prompt``) when
    they name one, else the task's own (its folder's prompt file), else (an own env, recorded
    frames) the generic prompt."""
    if vlm is not None and getattr(vlm, "prompt_file", None):
        from cerl_deploy.experts.vlm.prompts import load_template

        return load_template(vlm.prompt_file)
    if not is_builtin(task):
        from cerl_deploy.experts.vlm.prompts import GENERIC

        return GENERIC
    return get_task(task).prompt_template()


def __getattr__(name: str) -> Any:
    if name in ("CerlEnv", "oracle_query"):
        from cerl_deploy.tasks import base

        return getattr(base, name)
    raise AttributeError(f"module 'cerl_deploy.tasks' has no attribute {name!r}")


__all__ = ["CerlEnv", "TASKS", "Task", "TaskValues", "get_task", "is_builtin", "make_env", "oracle_query", "vlm_template"]
