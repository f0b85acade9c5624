"""One expert answering a tree's conditions tick by tick: the per-tick adapter of ``cerl-run``.

:class:`ExpertAnswerer` turns each condition a traversal visits into one
:class:`~cerl_deploy.experts.base.LabelRequest` for the env's current state (episode and step as
provenance, so a VLM's "Previous Reasoning" follows the episode) and asks the expert, one request
at a time: the traversal decides which condition comes next from the answer before.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cerl_deploy.executor import Decide
from cerl_deploy.experts.base import Expert, LabelRequest
from cerl_deploy.tree import TreeSpec


class ExpertAnswerer:
    """An :class:`~cerl_deploy.tasks.episodes.Answerer` backed by any :class:`Expert`.

    ``env`` is a built-in env (its oracle gives oracle experts their ground truth, its
    ``describe()`` gives a VLM the game context); a tick at ``step_count == 0`` starts a new episode.
    """

    def __init__(self, expert: Expert, env: Any, spec: TreeSpec):
        self.expert = expert
        self.name = expert.name
        self._env = getattr(env, "unwrapped", env)
        self._vocabulary = spec.vocabulary
        self._episode = -1

    def begin_tick(self, obs: np.ndarray) -> Decide:
        env, vocabulary, expert = self._env, self._vocabulary, self.expert
        step = getattr(env, "step_count", None)
        if step == 0 or self._episode < 0:
            self._episode += 1
        episode, step = self._episode, -1 if step is None else int(step)

        def decide(query_id: int) -> bool:
            request = LabelRequest.from_env(env, obs, vocabulary[query_id], episode=episode, step=step)
            return expert.answer([request])[0].label

        return decide
