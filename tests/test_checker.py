import itertools
import random
import time

import pytest

from cerl_deploy.checker import check_tree
from cerl_deploy.executor import Executor
from cerl_deploy.tree import TreeSpec
from tests.helpers.trees import TREE_FILES
from tests.helpers.trees import act, cond, deco, node


@pytest.mark.parametrize("path", TREE_FILES, ids=lambda p: p.stem)
def test_paper_trees_pass(path):
    report = check_tree(TreeSpec.load(path))
    assert report.ok and not report.unreachable


def test_dead_end_gives_a_counterexample_that_replays():
    spec = TreeSpec.from_dict(node("selector", node("sequence", cond("a"), act("X")),
                                   node("sequence", cond("b"), act("Y"))))
    report = check_tree(spec)
    assert not report.ok
    cx = report.counterexample
    assert [(v.query_id, v.decision) for v in cx.traversal.visits] == [(0, False), (1, False)]
    assert cx.traversal.action_nodes == () and "without an action" in cx.reason


def test_two_actions_are_caught():
    spec = TreeSpec.from_dict(node("selector", node("sequence", cond("a"), act("X"), act("Y")), act("Z")))
    report = check_tree(spec)
    assert report.counterexample.reason == "a tick can run 2 actions"
    assert [v.decision for v in report.counterexample.traversal.visits] == [True]


def test_shared_queries_get_one_answer_per_tick():
    # "a" then "not a" can never both hold: the second sequence is unreachable, and no dead end
    # exists although the outcome "a=False, then a=True" would be one if answers were per node.
    tree = node("selector", node("sequence", cond("a"), act("X")),
                node("sequence", deco("inverter", cond("a")), act("Y")),
                node("sequence", cond("a"), act("Z")))
    report = check_tree(TreeSpec.from_dict(tree))
    assert report.ok and report.paths == 2
    assert [n.path for n in report.unreachable] == ["$.children[2]"]


def test_unreachable_after_an_unconditional_action():
    report = check_tree(TreeSpec.from_dict(node("selector", act("X"), node("sequence", cond("a"), act("Y")))))
    assert report.ok and [n.path for n in report.unreachable] == ["$.children[1]"]


def test_large_tree_counts_paths_without_enumerating_them():
    k = 24  # 48 conditions, 2^25 - 1 paths
    tree = node("selector", *[node("sequence", cond(f"q{i}a"), cond(f"q{i}b"), act(f"A{i}")) for i in range(k)], act("D"))
    start = time.process_time()
    report = check_tree(TreeSpec.from_dict(tree))
    assert report.ok and report.paths == 2 ** (k + 1) - 1 and report.max_conditions_per_tick == 2 * k
    assert time.process_time() - start < 5  # generous: it takes about a millisecond


def _random_tree(rng, depth, queries):
    if depth == 0 or rng.random() < 0.3:
        return cond(rng.choice(queries)) if rng.random() < 0.55 else act(rng.choice("XYZ"))
    kind = rng.choice(["selector", "sequence", "parallel", "inverter", "success_is_failure", "failure_is_success"])
    if kind in ("inverter", "success_is_failure", "failure_is_success"):
        return deco(kind, _random_tree(rng, depth - 1, queries))
    return node(kind, *[_random_tree(rng, depth - 1, queries) for _ in range(rng.randint(1, 3))])


def _brute_force(spec):
    """Every full assignment on the real executor: distinct paths, validity, ticked nodes."""
    ex = Executor(spec)
    paths, ok, leaves = set(), True, set()
    for bits in itertools.product([False, True], repeat=len(spec.vocabulary)):
        t = ex.traverse(lambda q: bits[q])
        paths.add(tuple((v.query_id, v.decision) for v in t.visits))
        ok &= len(t.action_nodes) == 1
        leaves |= {v.node_id for v in t.visits} | set(t.action_nodes)
    ticked = {n.id for n in spec.nodes if any(d.id in leaves for d in n.walk())}
    return len(paths), ok, ticked


@pytest.mark.parametrize("seed", range(150))
def test_analysis_agrees_with_py_trees_on_random_trees(seed):
    rng = random.Random(seed)
    spec = TreeSpec.from_dict(node("selector", _random_tree(rng, 4, ["a", "b", "c", "d"]), act("FALLBACK")))
    report = check_tree(spec)
    paths, ok, ticked = _brute_force(spec)
    assert (report.paths, report.ok, report.reachable) == (paths, ok, ticked), Executor(spec).display()
