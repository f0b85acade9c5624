"""Latency bookkeeping: samples per named segment, summarised as percentiles in milliseconds."""

from __future__ import annotations

from collections import defaultdict

import numpy as np

PERCENTILES = (50, 90, 99)


def summarize(samples_s: list[float] | np.ndarray) -> dict[str, float]:
    """p50/p90/p99/max/mean in milliseconds and the sample count, from samples in seconds."""
    x = np.asarray(samples_s, dtype=np.float64) * 1e3
    if x.size == 0:
        return {"n": 0}
    out = {f"p{p}": float(v) for p, v in zip(PERCENTILES, np.percentile(x, PERCENTILES))}
    out.update(max=float(x.max()), mean=float(x.mean()), n=int(x.size))
    return out


class LatencyLog:
    """Collects one sample per segment per event (a tick, an episode)."""

    def __init__(self) -> None:
        self.samples: dict[str, list[float]] = defaultdict(list)

    def add(self, **segments_s: float) -> None:
        for name, seconds in segments_s.items():
            self.samples[name].append(seconds)

    def summary(self) -> dict[str, dict[str, float]]:
        return {name: summarize(values) for name, values in self.samples.items()}


def format_latency_table(summary: dict[str, dict[str, float]], title: str = "latency per tick (ms)") -> str:
    """A fixed-width table, one row per segment."""
    cols = [f"p{p}" for p in PERCENTILES] + ["max", "mean"]
    width = max([len(k) for k in summary] + [len(title)])
    lines = [f"{title:<{width}}  " + "  ".join(f"{c:>9}" for c in cols)]
    for name, stats in summary.items():
        cells = "  ".join(f"{stats.get(c, float('nan')):>9.4f}" for c in cols)
        lines.append(f"{name:<{width}}  {cells}")
    return "\n".join(lines)
