"""Wall time per phase of a PPO iteration: the ``time/`` metrics and ``cerl-train --time-breakdown``.

Each phase adds its seconds to one name, so a row of metrics says where its iteration's time went:

- ``time/rollout_s``: the whole rollout, made of ``time/rollout_model_s`` (batched forwards and
  sampling), ``time/rollout_tree_s`` (the executors' ticks) and ``time/rollout_env_s`` (the vector
  env's steps: game, rendering, resets), plus the buffer bookkeeping;
- ``time/update_s``: the PPO epochs, of which ``time/er_s`` is the ER batches' forward passes
  (their backward is part of the minibatch's one backward pass);
- ``time/eval_s``: the greedy evaluation, on the iterations that have one;
- ``time/loop_labels_s``: with ``--loop-labels``, the round of greedy episodes after an evaluation
  (:mod:`training.loop_labels`);
- ``time/iteration_s``: all of it.
"""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager
from typing import Iterator

PHASES = ("time/rollout_s", "time/rollout_model_s", "time/rollout_tree_s", "time/rollout_env_s",
          "time/update_s", "time/er_s", "time/eval_s", "time/loop_labels_s", "time/iteration_s")

OPTIONAL_PHASES = ("time/eval_s", "time/loop_labels_s")
"""Phases of some iterations only; the breakdown leaves out the loop rounds of a run without them."""


class PhaseTimer:
    """Seconds summed per phase name; :meth:`take` hands them over and starts again."""

    def __init__(self) -> None:
        self.seconds: defaultdict[str, float] = defaultdict(float)

    @contextmanager
    def phase(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - start

    def take(self) -> dict[str, float]:
        taken = {name: round(seconds, 4) for name, seconds in self.seconds.items()}
        self.seconds.clear()
        return taken


def breakdown_table(rows: list[dict]) -> str:
    """Mean seconds per PPO iteration of each ``time/`` phase over metric ``rows`` (the ``rl`` ones
    that have ``time/iteration_s``), with each phase's share of the iteration."""
    timed = [r for r in rows if r.get("phase") == "rl" and "time/iteration_s" in r]
    if not timed:
        return "time breakdown: no timed PPO iterations in this run"
    total = sum(r["time/iteration_s"] for r in timed) / len(timed)
    lines = [f"time per PPO iteration (mean of {len(timed)}; evaluation on {sum('time/eval_s' in r for r in timed)})",
             f"  {'phase':<22} {'s / iteration':>14} {'share':>7}"]
    for name in PHASES:
        if name in OPTIONAL_PHASES and not any(name in r for r in timed):
            continue
        mean = sum(r.get(name, 0.0) for r in timed) / len(timed)
        indent = "    " if name in ("time/rollout_model_s", "time/rollout_tree_s", "time/rollout_env_s", "time/er_s") else "  "
        label = indent + name.removeprefix("time/").removesuffix("_s")
        lines.append(f"{label:<24} {mean:>14.3f} {100 * mean / total if total else 0:>6.1f}%")
    return "\n".join(lines)
