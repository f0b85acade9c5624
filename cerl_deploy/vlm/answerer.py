"""``cerl-run --expert vlm``: the VLM answers every condition the traversal visits, one request per
query and tick (:class:`~cerl_deploy.episodes.AnswererStepper` reuses the answer when a tick asks again).

A tick's conditions are asked one after the other (the answer to one decides which is next), so
``cerl-run`` makes sequential requests; the previous answer's reasoning fills the prompt's
"Previous Reasoning" slot within an episode and is cleared when a new episode starts.
"""

from __future__ import annotations

import numpy as np

from cerl_deploy.executor import Decide
from cerl_deploy.tree import TreeSpec
from cerl_deploy.vlm.client import VLMClient
from cerl_deploy.vlm.prompts import build_prompt


class VLMAnswerer:
    """An :class:`~cerl_deploy.episodes.Answerer` backed by a :class:`VLMClient`."""

    def __init__(self, client: VLMClient, env, spec: TreeSpec, template: str):
        self.client = client
        self.name = f"vlm:{client.config.model}"
        self._env = getattr(env, "unwrapped", env)
        self._vocabulary = spec.vocabulary
        self._template = template
        self._thought: str | None = None

    def begin_tick(self, obs: np.ndarray) -> Decide:
        env = self._env
        if getattr(env, "step_count", None) == 0:  # the first tick of an episode
            self._thought = None
        context = env.describe()

        def decide(query_id: int) -> bool:
            prompt = build_prompt(self._template, self._vocabulary[query_id], context, self._thought)
            answer = self.client.ask(prompt, obs)
            self._thought = answer.thought
            return answer.label

        return decide
