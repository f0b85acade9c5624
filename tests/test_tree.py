import json

import pytest

from cerl_deploy.errors import TreeError
from cerl_deploy.tree import TreeSpec
from tests.helpers.trees import TREE_FILES, TREES
from tests.helpers.trees import act, cond, deco, node


def _queries(obj):
    if obj["type"] == "condition":
        yield obj["function"]
    for child in obj.get("children", []):
        yield from _queries(child)


@pytest.mark.parametrize("path", TREE_FILES, ids=lambda p: p.stem)
def test_paper_trees_parse_with_exact_queries(path):
    spec = TreeSpec.load(path)
    raw = json.loads(path.read_text())
    assert spec.vocabulary == tuple(dict.fromkeys(_queries(raw)))
    assert [n.id for n in spec.nodes] == list(range(len(spec.nodes)))
    for c in spec.conditions:
        assert spec.vocabulary[c.query_id] == c.function


def test_known_counts_of_the_frozenlake_tree():
    spec = TreeSpec.load(TREES / "frozenlake.json")
    assert (len(spec.nodes), len(spec.conditions), len(spec.vocabulary)) == (18, 8, 8)
    assert spec.actions == ("RIGHT", "DOWN", "LEFT", "UP")
    assert spec.vocabulary[0] == "Does moving RIGHT lead to a non-hole tile?"


def test_ids_are_preorder_and_paths_name_the_place():
    spec = TreeSpec.from_dict(node("selector", node("sequence", cond("a"), act("X")), act("Y")))
    assert [(n.id, n.type, n.path) for n in spec.nodes] == [
        (0, "selector", "$"),
        (1, "sequence", "$.children[0]"),
        (2, "condition", "$.children[0].children[0]"),
        (3, "action", "$.children[0].children[1]"),
        (4, "action", "$.children[1]"),
    ]


def test_duplicate_names_and_repeated_queries_keep_distinct_ids():
    spec = TreeSpec.from_dict(node("selector", node("sequence", cond("a", "same"), act("X", "same")),
                                   node("sequence", cond("a", "same"), act("Y", "same")), act("Z", "same")))
    assert len({n.id for n in spec.nodes}) == len(spec.nodes)
    assert spec.vocabulary == ("a",)
    assert [c.query_id for c in spec.conditions] == [0, 0]


def test_fallback_alias_decorators_and_parallel():
    spec = TreeSpec.from_dict(node("fallback", deco("inverter", cond("a")), node("parallel", act("X"), policy="success_on_one"),
                                   {"type": "failure_is_success", "name": "f", "children": [act("Y")]}))
    assert spec.root.type == "selector"
    assert spec.nodes[3].policy == "success_on_one"
    assert spec.nodes[1].children[0].function == "a"


def test_sha256_ignores_whitespace_and_key_order():
    tree = node("selector", cond("a"), act("X"))
    a = TreeSpec.from_json(json.dumps(tree))
    b = TreeSpec.from_json(json.dumps(tree, indent=4, sort_keys=True))
    c = TreeSpec.from_dict(node("selector", cond("b"), act("X")))
    assert a.sha256 == b.sha256 != c.sha256


@pytest.mark.parametrize("path", TREE_FILES, ids=lambda p: p.stem)
def test_round_trip_through_to_dict(path):
    spec = TreeSpec.load(path)
    again = TreeSpec.from_dict(spec.to_dict())
    assert again.sha256 == spec.sha256
    assert again.vocabulary == spec.vocabulary


BAD = {
    "syntax": ('{"type": "selector",\n  "name": "R" "children": []}', "line 2 column 15", "invalid JSON"),
    "unknown type": (node("selector", {"type": "sequense", "name": "s", "children": [act("X")]}),
                     "$.children[0].type", "unknown node type 'sequense'"),
    "unknown key": (node("selector", act("X"), memory=True), "$.memory", "unknown key"),
    "empty composite": (node("selector", node("sequence")), "$.children[0].children", "at least one child"),
    "missing function": (node("selector", {"type": "condition", "name": "c"}, act("X")), "$.children[0]",
                         "missing 'function'"),
    "empty function": (node("selector", {"type": "action", "name": "a", "function": " "}), "$.children[0].function",
                       "non-empty string"),
    "two children on a decorator": (node("selector", {"type": "inverter", "name": "i", "children": [cond("a"), act("X")]}),
                                    "$.children[0].children", "exactly one child"),
    "missing name": (node("selector", {"type": "action", "function": "X"}), "$.children[0]", "missing 'name'"),
    "not an object": (node("selector", ["x"]), "$.children[0]", "expected a node"),
    "children not a list": ({"type": "sequence", "name": "s", "children": {"a": 1}}, "$.children", "expected a list"),
    "bad policy": (node("parallel", act("X"), policy="all"), "$.policy", "unknown parallel policy"),
    "duplicate key": ('{"type": "action", "name": "a", "function": "X", "function": "Y"}', "$.function", "duplicate key"),
    "missing type": ({"name": "r", "children": []}, "$", "missing 'type'"),
}


@pytest.mark.parametrize("case", BAD, ids=list(BAD))
def test_bad_trees_name_file_and_place(case, write_tree):
    content, place, fragment = BAD[case]
    path = write_tree(content)
    with pytest.raises(TreeError) as err:
        TreeSpec.load(path)
    message = str(err.value)
    assert message.startswith(f"{path}: {place}: "), message
    assert fragment in message
    assert "\n" not in message


def test_missing_file(tmp_path):
    with pytest.raises(TreeError, match="no such file"):
        TreeSpec.load(tmp_path / "nope.json")
