import pytest

from cerl_deploy.errors import TickError
from cerl_deploy.executor import Executor, Visit
from cerl_deploy.tree import TreeSpec
from tests.helpers.trees import TREES
from tests.helpers.trees import act, cond, deco, node


def tick(tree, answers):
    spec = TreeSpec.from_dict(tree)
    ex = Executor(spec)
    result = ex.tick(lambda q: answers[spec.vocabulary[q]])
    return result, ex


@pytest.mark.parametrize("less,greater,action,visited", [
    (True, False, "MOVE_RIGHT", [(0, True)]),
    (False, True, "MOVE_LEFT", [(0, False), (1, True)]),
    (False, False, "MOVE_RIGHT", [(0, False), (1, False)]),
])
def test_numberline_tree_known_answers(less, greater, action, visited):
    spec = TreeSpec.load(TREES / "numberline.json")
    ex = Executor(spec)
    answers = {0: less, 1: greater}
    result = ex.tick(answers.__getitem__)
    assert result.action == action, ex.display()
    assert list(result.decisions) == visited


def test_visits_record_node_ids_in_order_and_reactivity():
    tree = node("selector", node("sequence", cond("a"), cond("b"), act("X")), act("Y"))
    spec = TreeSpec.from_dict(tree)
    ex = Executor(spec)
    first = ex.tick(lambda q: True)
    assert first.action == "X" and first.visits == (Visit(2, 0, True), Visit(3, 1, True))
    # memory=False: the next tick starts again from the first child.
    second = ex.tick(lambda q: q == 1)
    assert second.action == "Y" and second.visits == (Visit(2, 0, False),)


@pytest.mark.parametrize("kind,child_ok,expected", [
    ("inverter", True, "Y"), ("inverter", False, "X"),
    ("success_is_failure", True, "Y"), ("failure_is_success", False, "X"),
])
def test_decorators(kind, child_ok, expected):
    tree = node("selector", node("sequence", deco(kind, cond("a")), act("X")), act("Y"))
    result, ex = tick(tree, {"a": child_ok})
    assert result.action == expected, ex.display()


def test_parallel_ticks_every_child():
    tree = node("selector", node("sequence", node("parallel", cond("a"), cond("b")), act("X")), act("Y"))
    result, ex = tick(tree, {"a": False, "b": True})
    assert [v.query_id for v in result.visits] == [0, 1]
    assert result.action == "Y", ex.display()


def test_dead_end_raises_naming_the_node():
    tree = node("selector", node("sequence", cond("a", "Is A"), act("X")), name="Root")
    spec = TreeSpec.from_dict(tree, source="t.json")
    with pytest.raises(TickError, match=r"t.json: tick ended without an action after 'Is A' \(\$.children\[0\].children\[0\]\)"):
        Executor(spec).tick(lambda q: False)


def test_two_actions_raise_naming_both():
    tree = node("sequence", act("X", "first"), act("Y", "second"))
    spec = TreeSpec.from_dict(tree, source="t.json")
    with pytest.raises(TickError, match=r"ran 2 actions: 'first' \(\$.children\[0\]\), 'second'"):
        Executor(spec).tick(lambda q: True)


def test_decide_errors_propagate_and_the_executor_recovers():
    spec = TreeSpec.from_dict(node("selector", node("sequence", cond("a"), act("X")), act("Y")))
    ex = Executor(spec)
    with pytest.raises(KeyError):
        ex.tick({}.__getitem__)
    assert ex.tick(lambda q: True).action == "X"


def test_greedy_thresholds_each_query_and_a_tie_is_true():
    from cerl_deploy.executor import greedy

    assert greedy([0.2, 0.5, 0.9]) == [False, True, True]
    assert greedy([[0.2, 0.5], [0.7, 0.1]], [0.1, 0.6]) == [[True, False], [True, False]]


def test_tick_probs_is_threshold_then_tick():
    spec = TreeSpec.load(TREES / "numberline.json")
    ex = Executor(spec)
    for probs, thresholds in [([0.9, 0.1], 0.5), ([0.4, 0.6], 0.5), ([0.4, 0.6], [0.3, 0.7])]:
        row = [p >= t for p, t in zip(probs, thresholds if isinstance(thresholds, list) else [thresholds] * 2)]
        assert ex.tick_probs(probs, thresholds) == ex.tick(row.__getitem__) == ex.tick_row(row)


def test_greedy_is_p_at_least_the_threshold_and_nan_reads_as_asked():
    import numpy as np

    from cerl_deploy.executor import decisions, greedy

    p = np.array([[0.5, 0.4999, np.nan], [1.0, 0.0, 0.7]], dtype=np.float32)
    assert greedy(p) == [[True, False, False], [True, False, True]]
    assert greedy(p, nan_answer=True)[0] == [True, False, True]
    assert greedy(p, np.array([0.6, 0.0, 0.8]))[1] == [True, True, False]  # one threshold per query
    assert greedy(p[1]) == [True, False, True] and decisions(p).tolist() == greedy(p)


def test_tick_rows_is_one_tick_per_row():
    import itertools

    spec = TreeSpec.load(TREES / "frozenlake.json")
    rows = [list(r) for r in itertools.product([False, True], repeat=len(spec.vocabulary))]
    ex = Executor(spec)
    assert ex.tick_rows(rows) == [Executor(spec).tick_row(r) for r in rows]
