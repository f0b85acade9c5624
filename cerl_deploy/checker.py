"""Static checks of a tree: every tick ends at exactly one action, whatever the conditions say.

The proof is an abstract execution of the tick that follows the traversal paths with the same
semantics as py_trees' reactive composites, but merges paths that reach a node in the same
*state*. A state is what can still influence the rest of the tick: the number of actions run so
far (0, 1, or "2 or more") and the answers already given to queries that occur at more than one
node (a query gets one answer per tick, as at run time where it depends only on the image and the
query). Answers to single-use queries can never be read again, so they are forgotten. The work is
then linear in the tree for the usual trees with distinct queries, e.g. a selector of 20
two-condition sequences has 2^20 paths but only a handful of states; it grows as 2^k only in the
k queries that the tree asks more than once.

Each state keeps one witness path; a failing witness is replayed on the real :class:`Executor`
before it is reported, so a counterexample is always one that py_trees itself produces.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Iterator

from py_trees.common import Status

from cerl_deploy.executor import Executor, Traversal
from cerl_deploy.tree import Node, TreeSpec

SUCCESS, FAILURE = Status.SUCCESS, Status.FAILURE


@dataclass(frozen=True)
class _Path:
    """A set of merged traversal paths that agree on everything the rest of the tick can see."""

    actions: int  # actions run so far, capped at 2
    shared: tuple[tuple[int, bool], ...]  # sorted answers to multi-use queries
    count: int  # how many concrete paths were merged here
    longest: int  # most conditions visited on any of them
    witness: tuple | None  # one concrete path, as a cons list of (query_id, answer)

    @property
    def key(self) -> tuple:
        return (self.actions, self.shared)


@dataclass(frozen=True)
class Counterexample:
    """A path of condition outcomes on which a tick does not end at exactly one action."""

    traversal: Traversal
    reason: str


@dataclass
class CheckReport:
    spec: TreeSpec
    paths: int = 0
    max_conditions_per_tick: int = 0
    counterexample: Counterexample | None = None
    reachable: set[int] = field(default_factory=set)

    @property
    def ok(self) -> bool:
        return self.counterexample is None

    @property
    def unreachable(self) -> list[Node]:
        """Topmost nodes that no path ticks (their descendants are left out)."""
        out: list[Node] = []

        def visit(node: Node) -> None:
            if node.id not in self.reachable:
                out.append(node)
            else:
                for child in node.children:
                    visit(child)

        visit(self.spec.root)
        return out


class _Analysis:
    def __init__(self, spec: TreeSpec):
        uses = Counter(n.query_id for n in spec.conditions)
        self.multi_use = {q for q, k in uses.items() if k > 1}
        self.reachable: set[int] = set()

    def run(self, node: Node, paths: list[_Path]) -> list[tuple[Status, _Path]]:
        """All (status, path) outcomes of ticking ``node`` from each of ``paths``, merged."""
        if paths:
            self.reachable.add(node.id)
        return _merge(self._outcomes(node, paths))

    def _outcomes(self, node: Node, paths: list[_Path]) -> Iterator[tuple[Status, _Path]]:
        if node.type == "action":
            for p in paths:
                yield SUCCESS, _Path(min(p.actions + 1, 2), p.shared, p.count, p.longest, p.witness)
        elif node.type == "condition":
            for p in paths:
                yield from self._condition(node.query_id, p)  # type: ignore[arg-type]
        elif node.type in ("sequence", "selector"):
            stop = FAILURE if node.type == "sequence" else SUCCESS
            going = paths
            for child in node.children:
                outcomes = self.run(child, going)
                yield from ((s, p) for s, p in outcomes if s == stop)
                going = [p for s, p in outcomes if s != stop]
            yield from ((SUCCESS if stop == FAILURE else FAILURE, p) for p in going)
        elif node.type == "parallel":
            # py_trees ticks every child; any failure fails the parallel (no RUNNING leaves here).
            flagged: list[tuple[bool, _Path]] = [(False, p) for p in paths]
            for child in node.children:
                nxt: list[tuple[bool, _Path]] = []
                for failed in (False, True):
                    group = [p for f, p in flagged if f == failed]
                    nxt += [(failed or s == FAILURE, p) for s, p in self.run(child, group)]
                flagged = nxt
            yield from ((FAILURE if failed else SUCCESS, p) for failed, p in flagged)
        else:  # decorators
            for s, p in self.run(node.children[0], paths):
                if node.type == "inverter":
                    s = FAILURE if s == SUCCESS else SUCCESS
                elif node.type == "success_is_failure":
                    s = FAILURE
                elif node.type == "failure_is_success":
                    s = SUCCESS
                yield s, p

    def _condition(self, query_id: int, p: _Path) -> Iterator[tuple[Status, _Path]]:
        known = dict(p.shared)
        answers = (known[query_id],) if query_id in known else (True, False)
        for answer in answers:
            shared = p.shared
            if query_id in self.multi_use and query_id not in known:
                shared = tuple(sorted(p.shared + ((query_id, answer),)))
            yield (SUCCESS if answer else FAILURE), _Path(p.actions, shared, p.count, p.longest + 1,
                                                          ((query_id, answer), p.witness))


def _merge(outcomes: Iterator[tuple[Status, _Path]]) -> list[tuple[Status, _Path]]:
    merged: dict[tuple, tuple[Status, _Path]] = {}
    for status, p in outcomes:
        key = (status, p.key)
        if key in merged:
            q = merged[key][1]
            p = _Path(q.actions, q.shared, q.count + p.count, max(q.longest, p.longest), q.witness)
        merged[key] = (status, p)
    return list(merged.values())


def check_tree(spec: TreeSpec) -> CheckReport:
    """Prove that every tick of ``spec`` ends at exactly one action, or find a counterexample."""
    analysis = _Analysis(spec)
    outcomes = analysis.run(spec.root, [_Path(0, (), 1, 0, None)])
    report = CheckReport(spec, reachable=analysis.reachable)
    report.paths = sum(p.count for _, p in outcomes)
    report.max_conditions_per_tick = max(p.longest for _, p in outcomes)
    bad = [p for _, p in outcomes if p.actions != 1]
    if bad:
        report.counterexample = _replay(spec, bad[0].witness)
    return report


def _replay(spec: TreeSpec, witness: tuple | None) -> Counterexample:
    """Run the witness answers on the real executor: the counterexample py_trees produces."""
    answers: dict[int, bool] = {}
    while witness is not None:
        (query_id, answer), witness = witness
        answers[query_id] = answer
    executor = Executor(spec)
    traversal = executor.traverse(lambda q: answers.get(q, False))
    if len(traversal.action_nodes) == 1:  # the analysis and py_trees disagree: a bug here
        raise AssertionError(f"checker counterexample did not replay on py_trees: {answers}")
    n = len(traversal.action_nodes)
    return Counterexample(traversal, f"a tick can run {n} actions" if n else "a tick can end without an action")


def format_counterexample(spec: TreeSpec, cx: Counterexample) -> str:
    """One line per condition on the failing path, then what the tick did."""
    lines = []
    for v in cx.traversal.visits:
        node = spec.nodes[v.node_id]
        lines.append(f"  {node.name!r} ({node.path}) = {v.decision}: {node.function}")
    actions = [spec.nodes[i] for i in cx.traversal.action_nodes]
    if actions:
        lines.append("  -> actions run: " + ", ".join(f"{a.function!r} at {a.name!r} ({a.path})" for a in actions))
    else:
        lines.append(f"  -> no action (root {cx.traversal.status.value})")
    return "\n".join(lines)
