"""Confidence intervals for success rates: Wilson per run, Student t across seeds (numpy/stdlib only).

A success rate from ``n`` evaluation episodes is a binomial proportion: :func:`wilson_interval`
gives its score interval (Wilson 1927), which unlike the normal approximation stays inside [0, 1]
and is not empty at 0/n or n/n. Across seeds (one rate per seed) :func:`seed_summary` gives the
mean, the sample standard deviation and the Student-t interval of the mean, with the t quantile
computed exactly for integer degrees of freedom (Abramowitz & Stegun 26.7.3-4), so no SciPy.

With 100 episodes the Wilson interval is about +-10 points around 50%: two runs that differ by
less than that are within evaluation noise. A t-interval over 2 seeds uses t = 12.71.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist
from typing import Iterable, Sequence

CONFIDENCE = 0.95


def normal_quantile(p: float) -> float:
    """The standard normal quantile (1.959964 for p = 0.975)."""
    return NormalDist().inv_cdf(p)


def wilson_interval(successes: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """The Wilson score interval of a proportion ``successes / n`` (no continuity correction)."""
    if n <= 0:
        raise ValueError(f"n must be positive, got {n}")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in [0, {n}], got {successes}")
    z = normal_quantile(0.5 + confidence / 2)
    p = successes / n
    denominator = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denominator
    half = z / denominator * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    # exact at the ends: the rounding of centre -/+ half would otherwise give 1e-17 instead of 0
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return low, high


def successes_of(rate: float, n: int) -> int:
    """The success count behind a rate measured on ``n`` episodes (reports store the rate)."""
    count = round(rate * n)
    if abs(count - rate * n) > 1e-6 * max(1, n):
        raise ValueError(f"{rate} is not a rate over {n} episodes")
    return int(count)


def t_cdf_two_sided(t: float, df: int) -> float:
    """P(|T| < t) for Student's t with integer ``df`` (A&S 26.7.3 odd df, 26.7.4 even df)."""
    if df < 1:
        raise ValueError(f"df must be >= 1, got {df}")
    theta = math.atan(abs(t) / math.sqrt(df))
    s, c = math.sin(theta), math.cos(theta)
    c2 = c * c
    if df % 2 == 1:
        term, total = c, c if df > 1 else 0.0  # sum of cos^(2k+1) terms, k = 0..(df-3)/2
        for k in range(1, (df - 1) // 2):
            term *= c2 * (2 * k) / (2 * k + 1)
            total += term
        return 2 / math.pi * (theta + s * total)
    term, total = 1.0, 1.0
    for k in range(1, df // 2):
        term *= c2 * (2 * k - 1) / (2 * k)
        total += term
    return s * total


def t_quantile(p: float, df: int) -> float:
    """The Student-t quantile t_{p, df} for p in (0.5, 1) (12.706 for p = 0.975, df = 1), by bisection."""
    if not 0.5 < p < 1:
        raise ValueError(f"p must be in (0.5, 1), got {p}")
    target = 2 * p - 1  # P(|T| < t)
    low, high = 0.0, math.pi / 2  # bisect on theta = atan(t / sqrt(df)), where the CDF is smooth
    for _ in range(100):
        mid = (low + high) / 2
        if t_cdf_two_sided(math.sqrt(df) * math.tan(mid), df) < target:
            low = mid
        else:
            high = mid
    return math.sqrt(df) * math.tan((low + high) / 2)


@dataclass(frozen=True)
class SeedSummary:
    """Across-seed statistics of one quantity: ``std`` is the sample std (ddof 1); the interval is
    mean +- t_{0.975, n-1} * std / sqrt(n). With one seed ``std``, ``low`` and ``high`` are NaN."""

    n: int
    mean: float
    std: float
    low: float
    high: float


def seed_summary(values: Iterable[float], confidence: float = CONFIDENCE,
                 bounds: tuple[float, float] | None = None) -> SeedSummary:
    """Mean, std and Student-t interval of ``values``; ``bounds`` clips the interval (e.g. (0, 1) for rates)."""
    xs = [float(v) for v in values]
    if not xs:
        raise ValueError("no values")
    n = len(xs)
    mean = math.fsum(xs) / n
    if n == 1:
        return SeedSummary(1, mean, math.nan, math.nan, math.nan)
    std = math.sqrt(math.fsum((x - mean) ** 2 for x in xs) / (n - 1))
    half = t_quantile(0.5 + confidence / 2, n - 1) * std / math.sqrt(n)
    low, high = mean - half, mean + half
    if bounds is not None:
        low, high = max(bounds[0], low), min(bounds[1], high)
    return SeedSummary(n, mean, std, low, high)


def pooled_wilson(rates: Sequence[float], episodes: Sequence[int], confidence: float = CONFIDENCE) -> tuple[float, float]:
    """The Wilson interval of all seeds' evaluation episodes taken together (episode noise only)."""
    successes = sum(successes_of(r, n) for r, n in zip(rates, episodes))
    return wilson_interval(successes, sum(episodes), confidence)


def overlap(a: tuple[float, float], b: tuple[float, float]) -> bool:
    """Whether two closed intervals share a point."""
    return a[0] <= b[1] and b[0] <= a[1]


def format_percent_interval(low: float, high: float, digits: int = 1) -> str:
    """``[34.7, 53.8]`` (percent); ``-`` for an undefined interval."""
    if math.isnan(low) or math.isnan(high):
        return "-"
    return f"[{100 * low:.{digits}f}, {100 * high:.{digits}f}]"
