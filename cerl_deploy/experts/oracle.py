"""The ground-truth expert: the env's oracle, optionally with label noise (an imperfect expert)."""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from cerl_deploy.errors import CerlError
from cerl_deploy.experts.base import ExpertAnswer, LabelRequest
from cerl_deploy.experts.noise import LabelNoise


class OracleExpert:
    """The ground-truth expert: answers ``request.oracle()``, flipped with probability ``noise``.

    ``noise`` is a rate or a :class:`~cerl_deploy.experts.noise.LabelNoise`; ``per_query`` overrides the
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
