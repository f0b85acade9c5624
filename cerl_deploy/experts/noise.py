"""Label noise for emulating an imperfect expert: a flip probability, optionally per query.

A noisy oracle answers ``truth != flip`` with ``flip ~ Bernoulli(rate(query))``: one uniform draw
per answer from a seeded ``numpy`` generator, so a run with the same seed flips the same answers.
Used by the training oracle (``cerl-train --expert oracle --expert-noise P``) and by the
answering oracle of ``cerl-run --expert oracle --expert-noise P``.

Per-query rates (``--expert-noise-query "QUERY=RATE"``, repeatable) override the default rate for
the queries they name; the text before the *last* ``=`` is the query, character for character.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

import numpy as np

from cerl_deploy.errors import CerlError


def _check_rate(rate: float, what: str) -> float:
    try:
        rate = float(rate)
    except (TypeError, ValueError):
        raise CerlError(f"{what}: the noise rate must be a number in [0, 1], got {rate!r}") from None
    if not 0.0 <= rate <= 1.0:
        raise CerlError(f"{what}: the noise rate must be a probability in [0, 1], got {rate}")
    return rate


@dataclass(frozen=True)
class LabelNoise:
    """Flip probability ``rate`` for every query, except those named in ``per_query``."""

    rate: float = 0.0
    per_query: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "rate", _check_rate(self.rate, "--expert-noise"))
        object.__setattr__(self, "per_query", {str(q): _check_rate(r, f"query {q!r}") for q, r in dict(self.per_query).items()})

    @classmethod
    def from_options(cls, rate: float = 0.0, per_query: Iterable[str] = ()) -> "LabelNoise":
        """From the CLI: a default rate and ``"QUERY=RATE"`` strings."""
        return cls(rate, dict(parse_query_rate(s) for s in per_query))

    @property
    def is_clean(self) -> bool:
        return self.rate == 0.0 and not any(self.per_query.values())

    def rate_for(self, query: str) -> float:
        return self.per_query.get(query, self.rate)

    def rates(self, queries: Sequence[str]) -> np.ndarray:
        return np.array([self.rate_for(q) for q in queries], dtype=np.float64)

    def flips(self, rng: np.random.Generator, queries: Sequence[str]) -> np.ndarray:
        """One uniform draw per query whenever any rate is set (so the draws do not depend on which
        queries are noisy); no draw at all for clean labels."""
        if self.is_clean:
            return np.zeros(len(queries), dtype=bool)
        return rng.random(len(queries)) < self.rates(queries)

    def tag(self) -> str:
        """A short name for the noise level: ``""`` when clean, ``"-noise0.1"``, plus a hash of the
        per-query rates when there are any (noisy labels are a different expert in the store)."""
        if self.is_clean:
            return ""
        tag = f"-noise{self.rate:g}"
        if self.per_query:
            digest = hashlib.sha256(json.dumps(sorted(self.per_query.items())).encode()).hexdigest()[:8]
            tag += f"-q{digest}"
        return tag

    def check_queries(self, vocabulary: Sequence[str], source: str = "the tree") -> None:
        """Fail on a per-query rate whose query is not in ``vocabulary`` (a typo would be silent)."""
        unknown = [q for q in self.per_query if q not in vocabulary]
        if unknown:
            raise CerlError(f"--expert-noise-query names {unknown[0]!r}, which is not a query of {source}")

    def to_dict(self) -> dict:
        return {"rate": self.rate, "per_query": dict(self.per_query)}


def parse_query_rate(text: str) -> tuple[str, float]:
    """``"QUERY=RATE"`` -> ``(QUERY, RATE)``; the split is at the last ``=``."""
    query, sep, rate = text.rpartition("=")
    if not sep or not query:
        raise CerlError(f"--expert-noise-query expects QUERY=RATE, got {text!r}")
    return query, _check_rate(rate.strip(), f"--expert-noise-query {text!r}")
