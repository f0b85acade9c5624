"""Expert-mode ticks: an answerer is asked each query once per tick, however often the tree repeats it."""

from cerl_deploy.episodes import AnswererStepper
from cerl_deploy.tree import TreeSpec
from trees import act, cond, deco, node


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
