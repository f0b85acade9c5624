"""Expert-mode ticks: an answerer is asked each query once per tick, however often the tree repeats it."""

from cerl_deploy.tasks.episodes import AnswererStepper
from cerl_deploy.tree import TreeSpec
from tests.helpers.trees import act, cond, deco, node


class FlipEveryCall:
    """Answers False the first time in a tick and True after: inconsistent unless asked once."""

    name = "flip"

    def __init__(self):
        self.calls_per_tick: list[list[int]] = []

    def begin_tick(self, obs):
        calls: list[int] = []
        self.calls_per_tick.append(calls)

        def decide(query_id: int) -> bool:
            calls.append(query_id)
            return len(calls) > 1

        return decide


def test_a_repeated_query_is_asked_once_per_tick():
    # "a" is asked by two nodes when it is false: the second reads it through an inverter.
    spec = TreeSpec.from_dict(node("selector", node("sequence", cond("a"), act("X")),
                                   node("sequence", deco("inverter", cond("a", name="a again")), act("Y"))))
    answerer = FlipEveryCall()
    stepper = AnswererStepper(spec, answerer)
    for _ in range(3):
        decision = stepper.step(None)
        # asked twice, the second answer (True) would fail the inverter and end the tick without an action
        assert decision.action == "Y"
        assert [(v.node_id, v.decision) for v in decision.trace.visits] == [(2, False), (6, False)]
        assert len(decision.node_times) == 4  # still one (start, end) pair per visit
        assert decision.probs.tolist() == [0.0]
    assert answerer.calls_per_tick == [[0], [0], [0]]


class TwoQueryEnv:
    """An oracle that says "a" is true and "b" false."""

    def answer(self, query):
        return query == "a"


def test_the_decision_grader_counts_all_decisions_per_node_and_distinct_pairs():
    import numpy as np

    from cerl_deploy.executor import Visit
    from cerl_deploy.tasks.episodes import DecisionGrader

    grader = DecisionGrader(["a", "b"])
    same, other = np.zeros((2, 2, 3), np.uint8), np.ones((2, 2, 3), np.uint8)
    assert grader.grade(TwoQueryEnv(), same, [Visit(0, 0, True), Visit(1, 1, True)]) == [True, False]
    grader.grade(TwoQueryEnv(), same, [Visit(1, 1, True)])  # the same wrong pair again
    grader.grade(TwoQueryEnv(), other, [Visit(1, 1, False)])
    assert (grader.checked, grader.agreed) == (4, 2) and grader.accuracy == 0.5
    assert grader.distinct_accuracy == 2 / 3  # (same, a) right, (same, b) wrong, (other, b) right
    assert dict(grader.node_checked) == {0: 1, 1: 3} and dict(grader.node_agreed) == {0: 1, 1: 1}
