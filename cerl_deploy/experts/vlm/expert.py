"""The VLM expert of the paper: a :class:`~cerl_deploy.experts.vlm.client.VLMClient` behind the Expert protocol.

One Chat Completions request per (image, query): the task's prompt (:mod:`cerl_deploy.experts.vlm.prompts`)
with the request's game context, the condition, the previous reasoning of the same episode where
the prompt has that slot, and the frame as a PNG data URL. A batch is answered concurrently, up
to the client's limit, and streamed (:class:`~cerl_deploy.experts.base.StreamingExpert`): the labelling
session commits each answer, with the whole response body as ``raw``, before it waits for the
next. A failed request (server down, unreadable answers) raises
:class:`~cerl_deploy.errors.ExpertUnavailable` after the answers already given.

The store name is ``vlm:MODEL``: labels dedupe and share a budget per model.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Callable, Iterator, Sequence

from cerl_deploy.errors import ExpertUnavailable
from cerl_deploy.experts.vlm.client import VLMClient
from cerl_deploy.experts.vlm.prompts import build_prompt, load_template, uses_previous_thought
from cerl_deploy.experts.base import ExpertAnswer, LabelRequest

EPISODES_REMEMBERED = 256
"""Episodes whose last thought is kept for the "Previous Reasoning" slot."""


class VLMExpert:
    """Answers label requests with a VLM (see the module docstring)."""

    def __init__(self, client: VLMClient, template: str | None = None, *, name: str | None = None):
        if template is None:
            if not client.config.prompt_file:
                raise ValueError("VLMExpert needs a template (a task's prompt) or the config's prompt_file")
            template = load_template(client.config.prompt_file)
        self.client = client
        self.template = template
        self.name = name or f"vlm:{client.config.model}"
        self._thoughts: OrderedDict[int, tuple[int, str]] = OrderedDict()  # episode -> (step, thought)
        self.on_answer: Callable[[], None] | None = None
        """Called after each answer arrives and before it is handed over (``cerl-train`` saves the
        usage there, so a killed run's spending is on disk before its label is)."""

    @property
    def usage(self):
        return self.client.usage

    def prompt(self, request: LabelRequest) -> str:
        """The prompt text for ``request`` (with the episode's previous thought, when the template has the slot)."""
        previous = None
        if uses_previous_thought(self.template) and request.episode >= 0 and request.episode in self._thoughts:
            previous = self._thoughts[request.episode][1]
        return build_prompt(self.template, request.query, request.context, previous)

    def answer_stream(self, requests: Sequence[LabelRequest]) -> Iterator[tuple[int, ExpertAnswer]]:
        prompts = [self.prompt(r) for r in requests]  # all before any answer: one batch, one history
        for index, answer in self.client.ask_many(zip(prompts, (r.image for r in requests))):
            self._remember(requests[index], answer.thought)
            if self.on_answer is not None:
                self.on_answer()
            yield index, ExpertAnswer(answer.label, answer.raw)

    def answer(self, requests: Sequence[LabelRequest]) -> list[ExpertAnswer]:
        answers: list[ExpertAnswer | None] = [None] * len(requests)
        try:
            for index, answer in self.answer_stream(requests):
                answers[index] = answer
        except ExpertUnavailable as exc:
            raise type(exc)(str(exc), answers=answers) from exc
        return answers  # type: ignore[return-value]

    def _remember(self, request: LabelRequest, thought: str) -> None:
        if request.episode < 0:
            return
        before = self._thoughts.get(request.episode)
        if before is None or request.step >= before[0]:
            self._thoughts[request.episode] = (request.step, thought)
            self._thoughts.move_to_end(request.episode)
            while len(self._thoughts) > EPISODES_REMEMBERED:
                self._thoughts.popitem(last=False)
