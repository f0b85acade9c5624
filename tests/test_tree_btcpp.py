"""The exported XML in BehaviorTree.CPP itself (through its Python binding, ``behaviortreepy``):
it loads, and every decision path ticks the same conditions, in the same order, to the same
actions and root status as this project's py_trees executor.

Why the XML is rewritten before loading: ``behaviortreepy`` 0.1.4 registers Python nodes only
through ``register_simple_condition`` / ``register_simple_action``, which declare no ports, and
BehaviorTree.CPP refuses any attribute on a node that is not one of its declared ports ("a port
with name [query] is found in the XML ... but not in the providedPorts()"). The Groot2 form keeps
the query and label as ports of the two registered types, so the test moves them into the node
type instead: every ``CerlCondition`` / ``CerlAction`` becomes a node type of its own named after
its preorder id (``Leaf_7``), with its ``name`` kept and everything above the leaves (composites,
decorators, parallels and their attributes) untouched. ``test_ports_are_why_the_leaves_are_renamed``
checks that this is the only obstacle.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import pytest
from hypothesis import HealthCheck, given, settings

from cerl_deploy.checker import check_tree
from cerl_deploy.tree import TreeSpec
from cerl_deploy.tree_xml import ACTION_ID, CONDITION_ID, to_xml
from tests.helpers.trees import TREE_FILES
from tests.helpers.tree_strategies import decision_paths, trees

btcpp = pytest.importorskip("behaviortreepy")

STATUS = {btcpp.NodeStatus.SUCCESS: "SUCCESS", btcpp.NodeStatus.FAILURE: "FAILURE"}


# from-xml also reads BehaviorTree.CPP's plain Sequence and Fallback (they remember a RUNNING child,
# which cerl leaves never return); the tests tick that spelling too, to show it is the same tree.
PLAIN = {"ReactiveSequence": "Sequence", "ReactiveFallback": "Fallback"}


def port_free(xml: str, plain: bool = False) -> str:
    """The exported XML with each leaf turned into its own port-free node type ``Leaf_<id>``
    (and, with ``plain``, the reactive composites spelled as plain ones)."""
    root = ET.fromstring(xml)
    (tree,) = root.iter("BehaviorTree")
    for node_id, element in enumerate(e for e in tree.iter() if e is not tree):  # preorder = node ids
        if element.tag in (CONDITION_ID, ACTION_ID):
            element.tag = f"Leaf_{node_id}"
            element.attrib = {"name": element.attrib["name"]}
        elif plain:
            element.tag = PLAIN.get(element.tag, element.tag)
    return ET.tostring(root, encoding="unicode")


class BTCppTree:
    """One BehaviorTree.CPP tree for ``spec``, ticked with given answers; records what it visited."""

    def __init__(self, spec: TreeSpec, plain: bool = False):
        self.spec = spec
        self.answers: dict[int, bool] = {}
        self.visits: list[tuple[int, bool]] = []
        self.actions: list[int] = []
        factory = btcpp.BehaviorTreeFactory()
        for node in spec.nodes:
            if node.type == "condition":
                factory.register_simple_condition(f"Leaf_{node.id}", self._condition(node))
            elif node.type == "action":
                factory.register_simple_action(f"Leaf_{node.id}", self._action(node))
        self.tree = factory.create_tree_from_text(port_free(to_xml(spec), plain))

    def _condition(self, node):
        def tick(bt_node):
            assert bt_node.name() == node.name
            answer = self.answers[node.query_id]  # KeyError: BT.CPP asked what py_trees did not
            self.visits.append((node.id, answer))
            return btcpp.NodeStatus.SUCCESS if answer else btcpp.NodeStatus.FAILURE
        return tick

    def _action(self, node):
        def tick(bt_node):
            assert bt_node.name() == node.name
            self.actions.append(node.id)
            return btcpp.NodeStatus.SUCCESS
        return tick

    def tick(self, answers: dict[int, bool]) -> tuple[list[tuple[int, bool]], list[int], str]:
        self.answers, self.visits, self.actions = answers, [], []
        status = self.tree.tick_once()
        return self.visits, self.actions, STATUS[status]


def assert_same_ticks(spec: TreeSpec) -> int:
    """Tick BehaviorTree.CPP trees (both spellings) through every decision path; returns the number
    of paths. One tree serves all paths, so state left over from a tick would show."""
    reactive, plain = BTCppTree(spec), BTCppTree(spec, plain=True)
    paths = 0
    for answers, traversal in decision_paths(spec):
        expected = ([(v.node_id, v.decision) for v in traversal.visits], list(traversal.action_nodes),
                    traversal.status.value)
        assert reactive.tick(answers) == expected, answers
        assert plain.tick(answers) == expected, ("plain", answers)
        paths += 1
    return paths


def test_ports_are_why_the_leaves_are_renamed():
    spec = TreeSpec.load(TREE_FILES[0])
    factory = btcpp.BehaviorTreeFactory()
    factory.register_simple_condition(CONDITION_ID, lambda node: btcpp.NodeStatus.SUCCESS)
    factory.register_simple_action(ACTION_ID, lambda node: btcpp.NodeStatus.SUCCESS)
    with pytest.raises(RuntimeError, match=r"a port with name \[query\] is found in the XML"):
        factory.create_tree_from_text(to_xml(spec))


@pytest.mark.parametrize("path", TREE_FILES, ids=lambda p: p.stem)
def test_example_trees_tick_alike_on_every_decision_path(path):
    spec = TreeSpec.load(path)
    bt = BTCppTree(spec)
    paths = 0
    for answers, traversal in decision_paths(spec):
        # The same conditions in the same order with the same answers, then the same action.
        assert len(traversal.action_nodes) == 1  # the example trees are valid: one action a tick
        expected_action = spec.nodes[traversal.action_nodes[0]].function
        visits, actions, _ = bt.tick(answers)
        assert visits == [(v.node_id, v.decision) for v in traversal.visits], answers
        assert [spec.nodes[a].function for a in actions] == [expected_action], answers
        paths += 1
    assert paths == check_tree(spec).paths  # every decision path the checker counts was ticked
    assert assert_same_ticks(spec) == paths


@settings(max_examples=60, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
@given(trees)
def test_random_trees_tick_alike_on_every_decision_path(spec):
    """Every node type, valid or not as a cerl tree: same visits, actions and root status."""
    assert assert_same_ticks(spec) >= 1
