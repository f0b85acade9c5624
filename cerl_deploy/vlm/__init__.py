"""A real VLM as the expert: the paper's prompts, an OpenAI-compatible client, answer parsing.

Torch-free (``cerl-run`` uses it). :mod:`~cerl_deploy.vlm.prompts` holds the seven task prompts,
:mod:`~cerl_deploy.vlm.parse` reads the JSON verdict, :mod:`~cerl_deploy.vlm.client` talks to the
server (retries, backoff, concurrency, usage and cost), :mod:`~cerl_deploy.vlm.answerer` answers a
tree's conditions for ``cerl-run``, and :mod:`~cerl_deploy.vlm.fake_server` is a local
OpenAI-compatible server for tests and demos.
"""

from cerl_deploy.vlm.client import (
    ServerUnavailable,
    UnreadableAnswers,
    VLMAnswer,
    VLMClient,
    VLMConfig,
    VLMUsage,
)
from cerl_deploy.vlm.parse import UnparseableAnswer, Verdict, parse_verdict
from cerl_deploy.vlm.prompts import PROMPTS, build_prompt, task_template

__all__ = ["PROMPTS", "ServerUnavailable", "UnparseableAnswer", "UnreadableAnswers", "VLMAnswer", "VLMClient",
           "VLMConfig", "VLMUsage", "Verdict", "build_prompt", "parse_verdict", "task_template"]
