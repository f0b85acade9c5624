"""Executes a :class:`TreeSpec` with py_trees: reactive composites, one action per tick.

The py_trees tree is built once. Condition leaves ask a ``decide(query_id) -> bool`` callback
given to :meth:`Executor.tick` and record what they saw; action leaves record their label and
succeed. A tick must end at exactly one action (the paper's assumption); anything else raises a
:class:`TickError` that names the node. ``cerl-check`` proves that statically for a tree.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np
import py_trees
from py_trees.common import ParallelPolicy, Status

from cerl_deploy.errors import TickError
from cerl_deploy.tree import Node, TreeSpec

Decide = Callable[[int], bool]


DEFAULT_THRESHOLD = 0.5
"""The greedy rule's default: a condition is true when p(true) >= 0.5."""


def decisions(probs: Any, thresholds: Any = DEFAULT_THRESHOLD) -> np.ndarray:
    """The greedy decisions as a bool array (for agreement counts); :func:`greedy` for ticking."""
    return np.asarray(probs) >= thresholds


def greedy(probs: Any, thresholds: Any = DEFAULT_THRESHOLD, *, nan_answer: bool = False) -> list:
    """The greedy decisions: a query is true when its p(true) >= its threshold. ``probs`` is one
    row ``[V]`` or a batch ``[B, V]``; ``thresholds`` a scalar or one per query. A NaN reads as
    ``nan_answer`` (``p >= t`` alone would read it as False). Plain lists of bools come back (what
    :meth:`Executor.tick_row` reads fastest).

    This is the one thresholding rule of the project: the runtime, training's evaluation, the
    episode harness and the benchmarks all decide through it (with :meth:`Executor.tick_probs`)."""
    p = np.asarray(probs)
    answers = decisions(p, thresholds)
    if nan_answer:
        answers |= np.isnan(p)
    return answers.tolist()


@dataclass(frozen=True, slots=True)
class Visit:
    """One condition evaluated during a tick."""

    node_id: int
    query_id: int
    decision: bool


@dataclass(frozen=True, slots=True)
class Traversal:
    """What one pass over the tree did, before any validity check."""

    visits: tuple[Visit, ...]
    action_nodes: tuple[int, ...]
    status: Status


@dataclass(frozen=True, slots=True)
class TickResult:
    """The outcome of a valid tick: the action and the conditions visited, in order."""

    action: str
    action_node: int
    visits: tuple[Visit, ...]

    @property
    def decisions(self) -> tuple[tuple[int, bool], ...]:
        """``(query_id, decision)`` for each visited condition."""
        return tuple((v.query_id, v.decision) for v in self.visits)


class _TickLog:
    """Per-tick scratch shared by the leaves: the callback and what the leaves recorded."""

    __slots__ = ("decide", "visits", "actions")

    def __init__(self) -> None:
        self.decide: Decide = _no_decide
        self.visits: list[Visit] = []
        self.actions: list[int] = []


def _no_decide(query_id: int) -> bool:
    raise RuntimeError("condition ticked outside Executor.tick")


class ConditionLeaf(py_trees.behaviour.Behaviour):
    """A condition node: SUCCESS when ``decide(query_id)`` is true, FAILURE otherwise."""

    def __init__(self, node: Node, log: _TickLog):
        super().__init__(name=node.name)
        self.node_id = node.id
        self.query_id = node.query_id
        self.log = log

    def update(self) -> Status:
        decision = bool(self.log.decide(self.query_id))
        self.log.visits.append(Visit(self.node_id, self.query_id, decision))
        return Status.SUCCESS if decision else Status.FAILURE


class ActionLeaf(py_trees.behaviour.Behaviour):
    """An action node: records its label as the tick's action and succeeds."""

    def __init__(self, node: Node, log: _TickLog):
        super().__init__(name=node.name)
        self.node_id = node.id
        self.log = log

    def update(self) -> Status:
        self.log.actions.append(self.node_id)
        return Status.SUCCESS


_DECORATORS = {
    "inverter": py_trees.decorators.Inverter,
    "success_is_failure": py_trees.decorators.SuccessIsFailure,
    "failure_is_success": py_trees.decorators.FailureIsSuccess,
}


class Executor:
    """Ticks one tree. Not thread-safe: give each thread (or agent) its own executor."""

    def __init__(self, spec: TreeSpec):
        self.spec = spec
        self._log = _TickLog()
        self.root = self._build(spec.root)

    def _build(self, node: Node) -> py_trees.behaviour.Behaviour:
        if node.type == "condition":
            return ConditionLeaf(node, self._log)
        if node.type == "action":
            return ActionLeaf(node, self._log)
        children = [self._build(c) for c in node.children]
        if node.type in _DECORATORS:
            return _DECORATORS[node.type](name=node.name, child=children[0])
        if node.type == "selector":
            return py_trees.composites.Selector(node.name, memory=False, children=children)
        if node.type == "sequence":
            return py_trees.composites.Sequence(node.name, memory=False, children=children)
        policy = ParallelPolicy.SuccessOnOne() if node.policy == "success_on_one" else ParallelPolicy.SuccessOnAll()
        return py_trees.composites.Parallel(node.name, policy=policy, children=children)

    def traverse(self, decide: Decide) -> Traversal:
        """Tick once from the root and report what happened, valid or not."""
        log = self._log
        log.decide, log.visits, log.actions = decide, [], []
        try:
            self.root.tick_once()
        finally:
            log.decide = _no_decide
        return Traversal(tuple(log.visits), tuple(log.actions), self.root.status)

    def tick(self, decide: Decide) -> TickResult:
        """Tick once; the traversal must run exactly one action."""
        t = self.traverse(decide)
        if len(t.action_nodes) != 1:
            raise TickError(self.describe_invalid(t))
        node = self.spec.nodes[t.action_nodes[0]]
        return TickResult(action=node.function, action_node=node.id, visits=t.visits)  # type: ignore[arg-type]

    def tick_row(self, row: Sequence[bool]) -> TickResult:
        """Tick with every query's decision known up front: ``row[query_id]``."""
        return self.tick(row.__getitem__)

    def tick_probs(self, probs: Any, thresholds: Any = DEFAULT_THRESHOLD) -> TickResult:
        """Threshold one row of p(true) (:func:`greedy`) and tick: the greedy policy's tick."""
        return self.tick_row(greedy(probs, thresholds))

    def tick_rows(self, rows: Sequence[Sequence[bool]]) -> list[TickResult]:
        """One tick per row of decisions (a batch of images, a vector of envs): the tree is
        reactive and keeps no state between ticks, so one executor serves every row in turn."""
        tick = self.tick
        return [tick(row.__getitem__) for row in rows]

    def describe_invalid(self, t: Traversal) -> str:
        """Why a traversal is not a valid tick, naming the nodes involved."""
        nodes = self.spec.nodes
        seen = ", ".join(f"{nodes[v.node_id].name!r}={v.decision}" for v in t.visits) or "none"
        if not t.action_nodes:
            last = nodes[t.visits[-1].node_id] if t.visits else self.spec.root
            return (f"{self.spec.source}: tick ended without an action after {last.name!r} ({last.path}); "
                    f"root {t.status.value}; conditions: {seen}")
        ran = ", ".join(f"{nodes[i].name!r} ({nodes[i].path})" for i in t.action_nodes)
        return f"{self.spec.source}: tick ran {len(t.action_nodes)} actions: {ran}; conditions: {seen}"

    def display(self) -> str:
        """The tree with the statuses of the last tick (handy in failing tests)."""
        return py_trees.display.unicode_tree(self.root, show_status=True)
