"""What one tick of a deployed tree returns: the action, the trace of visited conditions, latency.

Kept apart from :mod:`cerl_deploy.runtime` so that the expert (oracle) mode of ``cerl-run``, the
profiler, the Chrome-trace writer and the rerun logger share the type without importing
onnxruntime.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cerl_deploy.executor import TickResult, Visit

LATENCY_SEGMENTS = ("total", "model", "tree", "rest")


@dataclass(frozen=True, slots=True)
class TickLatency:
    """Seconds spent in one tick (for a batch: in the whole batch), split into its parts.

    - ``total``: from the call to the returned action;
    - ``model``: inside ``session.run`` (fused: one call; lazy: the sum over the visited conditions;
      expert mode: the oracle's answers);
    - ``tree``: the py_trees traversal and its bookkeeping, less any model time inside it;
    - ``rest``: everything else (input checks, thresholding the probabilities).

    ``start`` is the ``time.perf_counter()`` reading at the call (for traces); ``model_calls``
    counts ``session.run`` calls; ``batch`` is the number of images the tick served.
    """

    start: float
    total: float
    model: float
    tree: float
    rest: float
    model_calls: int = 1
    batch: int = 1

    def as_dict(self) -> dict[str, float]:
        return {"total": self.total, "model": self.model, "tree": self.tree, "rest": self.rest}


@dataclass(frozen=True, slots=True)
class Decision:
    """The outcome of :meth:`Runtime.step`.

    ``trace`` is the executor's :class:`TickResult`: the visited conditions in order, each a
    ``Visit(node_id, query_id, decision)`` with ``query_id`` indexing the *tree's* vocabulary.
    ``probs[query_id]`` is p(true) for that query (NaN for queries lazy mode did not compute).
    ``node_times`` is only set when the runtime profiles nodes: ``(start, end)`` perf_counter
    readings of each visit's answer, flattened (``node_times[2*i]``, ``node_times[2*i+1]``).
    """

    action: str
    trace: TickResult
    latency: TickLatency
    probs: np.ndarray
    node_times: tuple[float, ...] | None = None

    @property
    def visits(self) -> tuple[Visit, ...]:
        return self.trace.visits

    @property
    def action_node(self) -> int:
        return self.trace.action_node

    def visited_probs(self) -> list[float]:
        """p(true) of each visited condition, in visit order."""
        probs = self.probs
        return [float(probs[v.query_id]) for v in self.trace.visits]

    def node_durations(self) -> list[float] | None:
        """Seconds spent answering each visited condition (when nodes are profiled)."""
        t = self.node_times
        if t is None:
            return None
        return [t[i + 1] - t[i] for i in range(0, len(t), 2)]
