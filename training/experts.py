"""The budgeted session that buys expert labels for training.

The experts themselves (the interface :class:`~cerl_deploy.experts.base.Expert`, the oracle, the
VLM) live in :mod:`cerl_deploy.experts`, torch-free, shared with ``cerl-run``.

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

from typing import Callable, Sequence

import numpy as np

from cerl_deploy.errors import CerlError, ExpertUnavailable
from cerl_deploy.experts.base import Expert, LabelRequest
from training.label_store import LabelStore

__all__ = ["BudgetExhausted", "LabelingSession"]

Pair = tuple[str, str]
"""(image key, query): what one label is bought for."""


class BudgetExhausted(CerlError):
    """A labelling call needed more new labels than the budget has left."""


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
        self.on_bought: Callable[[int], None] | None = None
        """Called with :attr:`spent` after each purchase (a progress bar over the budget)."""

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
        bought = self._buy_from_expert(misses)
        if bought and self.on_bought is not None:
            self.on_bought(self.spent)
        return bought

    def _buy_from_expert(self, misses: dict[Pair, LabelRequest]) -> dict[Pair, bool]:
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
