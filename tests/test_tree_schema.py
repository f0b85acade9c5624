"""The published JSON Schema agrees with TreeSpec: the example trees pass, refused trees fail."""

from __future__ import annotations

import json

import pytest
from hypothesis import given, settings

from cerl_deploy.tree_schema import tree_schema
from tests.helpers.trees import TREE_FILES
from tests.test_tree import BAD
from tests.helpers.tree_strategies import tree_dicts
from tests.helpers.trees import act, cond, node

jsonschema = pytest.importorskip("jsonschema")
VALIDATOR = jsonschema.Draft202012Validator(tree_schema())
# TreeSpec refuses these too, but JSON Schema sees parsed JSON: no syntax, no duplicate keys.
NOT_EXPRESSIBLE = {"syntax", "duplicate key"}


def test_the_schema_is_a_valid_draft_2020_12_schema():
    jsonschema.Draft202012Validator.check_schema(tree_schema())


@pytest.mark.parametrize("path", TREE_FILES, ids=lambda p: p.stem)
def test_example_trees_are_valid(path):
    VALIDATOR.validate(json.loads(path.read_text()))


@pytest.mark.parametrize("case", sorted(set(BAD) - NOT_EXPRESSIBLE))
def test_trees_that_treespec_refuses_are_refused(case):
    assert not VALIDATOR.is_valid(BAD[case][0])


@pytest.mark.parametrize("tree", [
    node("sequence", {"type": "inverter", "name": "i", "child": act("X"), "children": [act("Y")]}),
    node("sequence", cond("a"), act("X"), name=" "),
    {"type": "action", "name": "a", "function": 3},
])
def test_more_refused_trees(tree):
    assert not VALIDATOR.is_valid(tree)


@settings(max_examples=40, deadline=None, database=None)
@given(tree_dicts)
def test_trees_that_treespec_accepts_are_valid(tree):
    VALIDATOR.validate(tree)
