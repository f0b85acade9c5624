"""The one expert interface, torch-free: label requests in, answers out, batched.

- :class:`LabelRequest`: one (image, query) to be labelled, with the env's text context (for VLM
  prompts), the ground truth where the env has it (for oracle experts) and provenance.
- :class:`Expert`: the interface, batched (``answer(requests)``) so a VLM client can run requests
  concurrently; :class:`StreamingExpert` hands answers over as they arrive.

Training buys labels from an expert through its budgeted ``LabelingSession`` (``training.experts``);
``cerl-run`` asks one tick's conditions through :class:`~cerl_deploy.experts.answerer.ExpertAnswerer`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any, Callable, Iterator, Protocol, Sequence, runtime_checkable

import numpy as np

from cerl_deploy.errors import CerlError, UnknownQueryError


def check_image(image: np.ndarray) -> np.ndarray:
    """``image`` as a C-contiguous uint8 HxWx3 array; a :class:`~cerl_deploy.errors.CerlError` otherwise."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        got = f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
        raise CerlError(f"a label image must be a uint8 HxWx3 array, got {got}")
    return np.ascontiguousarray(image)


@dataclass(frozen=True, eq=False)
class LabelRequest:
    """One (image, query) to be labelled. Build from a built-in env with :meth:`from_env`."""

    image: np.ndarray
    """The observation the model sees: uint8 HxWx3."""
    query: str
    """The condition node's natural-language query."""
    context: str = ""
    """The env's text description of the state (``info["text"]``), for VLM prompts."""
    oracle: Callable[[], bool] | None = None
    """Ground truth from the env's privileged state *at request time*; only oracle experts call it."""
    episode: int = -1
    """Provenance: the episode the request came from (-1: unknown)."""
    step: int = -1
    """Provenance: the env step within the episode (-1: unknown)."""

    def __post_init__(self) -> None:
        check_image(self.image)
        if not isinstance(self.query, str) or not self.query:
            raise CerlError(f"a label request needs a non-empty query string, got {self.query!r}")

    @classmethod
    def from_env(cls, env: Any, image: np.ndarray, query: str, *, episode: int = -1, step: int = -1) -> "LabelRequest":
        """A request for a built-in env's current state, with the oracle's verdict taken now.

        ``functools.partial(env.answer, query)`` would read the env's state when the label is
        bought, which is wrong once the env has stepped; this snapshots the verdict instead. A
        query the env's oracle cannot answer gets an oracle that raises (a VLM never calls it).
        """
        env = getattr(env, "unwrapped", env)
        try:
            oracle = partial(bool, bool(env.answer(query)))  # a picklable constant callable
        except UnknownQueryError as exc:
            oracle = partial(_unanswerable, str(exc))
        return cls(image, query, env.describe(), oracle, episode, step)


def _unanswerable(message: str) -> bool:
    raise UnknownQueryError(message)


@dataclass(frozen=True)
class ExpertAnswer:
    """One expert verdict."""

    label: bool
    """True when the expert answers the query affirmatively (the condition SUCCEEDS)."""
    raw: str = ""
    """The expert's raw response (a VLM's text), stored with the label; empty for the oracle."""


@runtime_checkable
class Expert(Protocol):
    """Answers condition queries. Labels are bought through a :class:`LabelingSession`."""

    name: str
    """Identifies the expert in the store: labels are deduplicated and budgeted per name."""

    def answer(self, requests: Sequence[LabelRequest]) -> list[ExpertAnswer]:
        """One answer per request, in order.

        An expert that cannot answer raises :class:`~cerl_deploy.errors.ExpertUnavailable`; its
        ``answers`` may hold the answers it did get (``None`` elsewhere), which the session keeps.
        """
        ...


@runtime_checkable
class StreamingExpert(Expert, Protocol):
    """An expert that can hand over answers as they arrive (a VLM answering concurrently): the
    session commits each one before waiting for the next, so a crash mid-batch loses none."""

    def answer_stream(self, requests: Sequence[LabelRequest]) -> Iterator[tuple[int, ExpertAnswer]]:
        """``(index into requests, answer)`` pairs, each index once, in any order; raises
        :class:`~cerl_deploy.errors.ExpertUnavailable` (after the answers it has) when it cannot
        answer them all."""
        ...
