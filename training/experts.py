"""Experts that answer condition queries, and the budgeted session that buys their labels.

- :class:`LabelRequest`: one (image, query) to be labelled, with the env's text context (for VLM
  prompts), the ground truth where the env has it (for oracle experts) and provenance.
- :class:`Expert`: the interface, batched (``answer(requests)``) so a VLM client can run requests
  concurrently. :class:`OracleExpert` answers from the env's privileged state, optionally with
  label noise.
- :class:`LabelingSession`: the only way training buys labels. It charges an exact budget, looks
  every request up in the :class:`~training.label_store.LabelStore` first (a label already bought
  is free), and commits every bought label to the store before returning it.

## The budget rule
``spent`` is the number of labels in the store from this expert's ``name``, so it survives a
restart (``--resume`` continues the same budget) and ``remaining = max(0, budget - spent)``.
A request costs one label when its (image, query) is not in the store for this expert; repeats
of one (image, query) within a call cost one label together.

- :meth:`LabelingSession.label` is all or nothing: if the call needs more new labels than
  ``remaining``, it raises :class:`BudgetExhausted` before asking the expert anything, and the
  store is unchanged. Callers that must fit the budget trim with :meth:`~LabelingSession.cost`
  and ``remaining``, or use ``try_label``.
- :meth:`LabelingSession.try_label` buys the new labels in request order (first appearance)
  until the budget is spent and returns ``None`` for the requests it could not buy.

Either way the budget is spent exactly: never more than ``budget`` labels from one expert name,
however concurrently the expert answers one call (what to buy is decided before it is asked).
A request the expert fails on (:class:`~cerl_deploy.errors.ExpertUnavailable`) is not stored and
not counted; the answers it did give in the same call are committed before the error propagates.
One session per (store, expert name) at a time is assumed: two writers with the same name could
each pay for the same label (the store keeps one).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any, Callable, Iterator, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from cerl_deploy.errors import CerlError, ExpertUnavailable, UnknownQueryError
from cerl_deploy.noise import LabelNoise
from training.label_store import LabelStore, check_image

__all__ = ["BudgetExhausted", "Expert", "ExpertAnswer", "ExpertUnavailable", "LabelRequest", "LabelingSession",
           "OracleExpert", "StreamingExpert"]

Pair = tuple[str, str]
"""(image key, query): what one label is bought for."""


class BudgetExhausted(CerlError):
    """A labelling call needed more new labels than the budget has left."""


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


class OracleExpert:
    """The ground-truth expert: answers ``request.oracle()``, flipped with probability ``noise``.

    ``noise`` is a rate or a :class:`~cerl_deploy.noise.LabelNoise`; ``per_query`` overrides the
    rate for the queries it names. Flips come from a ``numpy`` generator seeded with ``seed``, one
    draw per answered request, so the same sequence of purchases gets the same flips. A flipped
    answer's ``raw`` is ``"noise-flipped"``. Noisy labels are a different expert: the default name
    carries the noise level, so they never dedupe against (or spend the budget of) clean oracle
    labels.
    """

    def __init__(self, noise: float | LabelNoise = 0.0, seed: int | None = None, name: str | None = None,
                 per_query: Mapping[str, float] | None = None):
        if isinstance(noise, LabelNoise):
            if per_query:
                noise = LabelNoise(noise.rate, {**noise.per_query, **per_query})
        else:
            if not 0.0 <= noise <= 1.0:
                raise ValueError(f"noise must be a probability in [0, 1], got {noise}")
            try:
                noise = LabelNoise(noise, per_query or {})
            except CerlError as exc:
                raise ValueError(str(exc)) from None
        self.label_noise = noise
        self.noise = noise.rate
        self.name = name or f"oracle{noise.tag()}"
        self._rng = np.random.default_rng(seed)

    def answer(self, requests: Sequence[LabelRequest]) -> list[ExpertAnswer]:
        truths = [self._truth(r) for r in requests]
        flips = self.label_noise.flips(self._rng, [r.query for r in requests])
        return [ExpertAnswer(t != bool(f), "noise-flipped" if f else "") for t, f in zip(truths, flips)]

    @staticmethod
    def _truth(request: LabelRequest) -> bool:
        if request.oracle is None:
            raise ValueError(
                f"OracleExpert needs ground truth for {request.query!r}: build requests with "
                "LabelRequest.from_env or pass oracle="
            )
        return bool(request.oracle())


class LabelingSession:
    """Buys labels from ``expert`` into ``store`` within ``budget`` (rule: module docstring)."""

    def __init__(self, expert: Expert, store: LabelStore, budget: int):
        if isinstance(budget, bool) or not isinstance(budget, (int, np.integer)) or budget < 0:
            raise ValueError(f"budget must be a non-negative integer, got {budget!r}")
        if not isinstance(getattr(expert, "name", None), str) or not expert.name:
            raise ValueError("an expert needs a non-empty string `name`")
        self.expert = expert
        self.store = store
        self.budget = int(budget)

    @property
    def spent(self) -> int:
        """Labels in the store from this expert, including those bought before a restart."""
        return self.store.count(self.expert.name)

    @property
    def remaining(self) -> int:
        """Labels this session may still buy."""
        return max(0, self.budget - self.spent)

    def cost(self, requests: Sequence[LabelRequest]) -> int:
        """How many new labels :meth:`label` would buy for ``requests`` (0 if all are stored)."""
        return len(self._split(requests)[2])

    def label(self, requests: Sequence[LabelRequest]) -> list[bool]:
        """Labels for all ``requests``, all or nothing: raises :class:`BudgetExhausted`, having
        bought nothing, when the new labels needed exceed ``remaining``."""
        pairs, known, misses = self._split(requests)
        remaining = self.remaining
        if len(misses) > remaining:
            raise BudgetExhausted(
                f"label budget exhausted: {len(misses)} new labels needed from {self.expert.name!r}, "
                f"{remaining} of {self.budget} remain"
            )
        known.update(self._buy(misses))
        return [known[p] for p in pairs]

    def try_label(self, requests: Sequence[LabelRequest]) -> list[bool | None]:
        """Labels for ``requests``, buying new ones in order while the budget lasts; ``None``
        for each request whose label was neither stored nor affordable."""
        pairs, known, misses = self._split(requests)
        affordable = dict(list(misses.items())[: self.remaining])
        known.update(self._buy(affordable))
        return [known.get(p) for p in pairs]

    def _split(self, requests: Sequence[LabelRequest]) -> tuple[list[Pair], dict[Pair, bool], dict[Pair, LabelRequest]]:
        """Each request's pair, the stored labels, and the first request of each unstored pair."""
        pairs = [(self.store.image_key(r.image), r.query) for r in requests]
        known: dict[Pair, bool] = {}
        misses: dict[Pair, LabelRequest] = {}  # insertion order = purchase order
        for pair, request in zip(pairs, requests):
            if pair in known or pair in misses:
                continue
            label = self.store.lookup_key(pair[0], pair[1], self.expert.name)
            if label is None:
                misses[pair] = request
            else:
                known[pair] = label
        return pairs, known, misses

    def _buy(self, misses: dict[Pair, LabelRequest]) -> dict[Pair, bool]:
        """Ask the expert, commit the answers, and return the labels as stored.

        Whatever the expert answered is committed, even when it fails on part of the batch
        (:class:`~cerl_deploy.errors.ExpertUnavailable` is re-raised after the commit): a label
        that was paid for is never lost, and a request that failed is neither stored nor counted.
        A :class:`StreamingExpert` has each answer committed as it arrives.
        """
        if not misses:
            return {}
        keys, requests = list(misses), list(misses.values())
        if callable(getattr(self.expert, "answer_stream", None)):
            return self._buy_streaming(keys, requests)
        try:
            answers = self.expert.answer(requests)
        except ExpertUnavailable as exc:
            done = [(r, a) for r, a in zip(requests, exc.answers or ()) if a is not None]
            if done:
                self.store.add_many([r for r, _ in done], [a for _, a in done], self.expert.name)
            raise
        if len(answers) != len(requests):
            raise CerlError(f"expert {self.expert.name!r} gave {len(answers)} answers to {len(requests)} requests")
        stored = self.store.add_many(requests, answers, self.expert.name)
        return dict(zip(misses, stored))

    def _buy_streaming(self, keys: list[Pair], requests: list[LabelRequest]) -> dict[Pair, bool]:
        bought: dict[Pair, bool] = {}
        for index, answer in self.expert.answer_stream(requests):
            if not 0 <= index < len(requests) or keys[index] in bought:
                raise CerlError(f"expert {self.expert.name!r} answered request {index} of {len(requests)} "
                                "twice or out of range")
            bought[keys[index]] = self.store.add(requests[index], answer, self.expert.name)
        if len(bought) != len(requests):
            raise CerlError(f"expert {self.expert.name!r} gave {len(bought)} answers to {len(requests)} requests")
        return bought
