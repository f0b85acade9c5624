"""BehaviorTree.CPP v4 XML: exact round trips, the accepted Groot2 spellings, one-line errors."""

from __future__ import annotations

import re

import pytest
from hypothesis import given, settings

from cerl_deploy.errors import TreeError
from cerl_deploy.tree import TreeSpec
from cerl_deploy.tree_xml import from_xml, load_xml, to_xml
from tests.helpers.trees import TREE_FILES
from tests.helpers.tree_strategies import trees
from tests.helpers.trees import act, cond, deco, node


def xml_of(body: str, extra: str = "") -> str:
    return f'<root BTCPP_format="4"{extra}><BehaviorTree ID="T">{body}</BehaviorTree></root>'


@pytest.mark.parametrize("path", TREE_FILES, ids=lambda p: p.stem)
def test_example_trees_round_trip_exactly(path):
    spec = TreeSpec.load(path)
    back = from_xml(to_xml(spec), "t.xml")
    assert back.canonical_json() == spec.canonical_json()
    assert back.vocabulary == spec.vocabulary


@settings(max_examples=150, deadline=None, database=None)
@given(trees)
def test_random_trees_round_trip_exactly(spec):
    assert from_xml(to_xml(spec)).canonical_json() == spec.canonical_json()


def test_the_mapping_of_every_node_type():
    spec = TreeSpec.from_dict(node("fallback", node(
        "parallel",
        deco("inverter", cond("a?", name="A")),
        deco("success_is_failure", act("L")),
        deco("failure_is_success", node("sequence", cond("b?"), act("R"))),
        policy="success_on_one", name="Both"), name="Root"))
    xml = to_xml(spec, tree_id="Demo")
    assert '<root BTCPP_format="4" main_tree_to_execute="Demo">' in xml
    assert '<ReactiveFallback name="Root">' in xml
    assert '<ParallelAll name="Both" max_failures="1" _cerl_policy="success_on_one">' in xml
    for tag in ("Inverter", "ForceFailure", "ForceSuccess", "ReactiveSequence"):
        assert f"<{tag} " in xml
    assert '<CerlCondition name="A" query="a?" />' in xml
    assert '<CerlAction name="L" label="L" />' in xml
    assert '<Condition ID="CerlCondition">' in xml and '<input_port name="query" type="std::string">' in xml
    assert '<Action ID="CerlAction">' in xml and '<input_port name="label" type="std::string">' in xml


def test_text_that_xml_must_escape_survives():
    query = 'Is "it" <here> & there? \'Yes\''
    spec = TreeSpec.from_dict(node("sequence", cond(query, name="  spaced  "), act("ü")))
    back = from_xml(to_xml(spec))
    assert back.nodes[1].function == query and back.nodes[1].name == "  spaced  "
    assert back.nodes[2].function == "ü"


def test_groot2_spellings_are_read():
    xml = xml_of('<Fallback><Sequence name="S"><Condition ID="CerlCondition" query="q?"/>'
                 '<Action ID="CerlAction" name="go" label="GO"/></Sequence>'
                 '<Control ID="ReactiveSequence" name="R"><SubTree ID="Leaf"/></Control></Fallback>',
                 ' main_tree_to_execute="T"') \
        .replace("</root>", '<BehaviorTree ID="Leaf"><CerlAction name="stay" label="STAY"/></BehaviorTree>'
                            '<TreeNodesModel><Action ID="CerlAction"/></TreeNodesModel></root>')
    spec = from_xml(xml)
    assert spec.to_dict() == node("selector", node("sequence", cond("q?", name="CerlCondition"), act("GO", "go"),
                                                   name="S"),
                                  node("sequence", act("STAY", "stay"), name="R"), name="Fallback")


@pytest.mark.parametrize("xml,where,message", [
    ('<root BTCPP_format="4"><a></root>', "line 1 column 29", "invalid XML: mismatched tag"),
    ('<root BTCPP_format="3"/>', "/root", 'only version "4"'),
    ('<root BTCPP_format="4"/>', "/root", "no <BehaviorTree>"),
    (xml_of('<SequenceWithMemory><CerlAction name="a" label="A"/></SequenceWithMemory>'),
     "/root/BehaviorTree[@ID='T']/SequenceWithMemory", "resumes at the failed child"),
    (xml_of('<ReactiveFallback><CerlAction label="A"/><Parallel success_count="1">'
            '<CerlAction label="B"/></Parallel></ReactiveFallback>'),
     "/root/BehaviorTree[@ID='T']/ReactiveFallback/Parallel", "use ParallelAll"),
    (xml_of('<ReactiveFallback><CerlAction label="A"/><CerlAction label="B"/><Repeat num_cycles="2">'
            '<CerlAction label="C"/></Repeat></ReactiveFallback>'),
     "/root/BehaviorTree[@ID='T']/ReactiveFallback/Repeat", "Repeat has no counterpart"),
    (xml_of('<ReactiveSequence><CerlAction label="A"/><CerlAction label="B" speed="2"/></ReactiveSequence>'),
     "/root/BehaviorTree[@ID='T']/ReactiveSequence/CerlAction[2]/@speed", "attribute not supported"),
    (xml_of('<CerlCondition name="c"/>'), "/root/BehaviorTree[@ID='T']/CerlCondition", "non-empty 'query'"),
    (xml_of('<ParallelAll max_failures="2"><CerlAction label="A"/></ParallelAll>'),
     "/root/BehaviorTree[@ID='T']/ParallelAll", 'only "1"'),
    (xml_of('<Inverter/>'), "/root/BehaviorTree[@ID='T']/Inverter", "exactly one child"),
    (xml_of('<Action ID="Inverter"><CerlAction label="A"/></Action>'), "/root/BehaviorTree[@ID='T']/Action",
     "Inverter is not an Action node"),
    (xml_of('<SubTree ID="T"/>'), "/root/BehaviorTree[@ID='T']/SubTree", "includes itself"),
    (xml_of('<SubTree ID="X" target="{t}"/>'), "/root/BehaviorTree[@ID='T']/SubTree/@target", "SubTree ports"),
])
def test_what_cannot_be_mapped_is_one_line_naming_the_element(xml, where, message):
    with pytest.raises(TreeError) as info:
        from_xml(xml, "in.xml")
    text = str(info.value)
    assert text.startswith(f"in.xml: {where}: "), text
    assert message in text and "\n" not in text


@pytest.mark.parametrize("tree,where,message", [
    (node("sequence", cond("bad\x01char", name="c"), act("A")), "$.children[0].function", r"U\+0001"),
    (node("sequence", cond("{key}", name="c"), act("A")), "$.children[0].function", "blackboard key"),
])
def test_values_xml_cannot_carry_are_refused_on_export(tree, where, message):
    with pytest.raises(TreeError, match=rf"^t\.json: {re.escape(where)}: .*{message}"):
        to_xml(TreeSpec.from_dict(tree, "t.json"))


def test_subtrees_that_expand_exponentially_are_refused():
    trees = ['<BehaviorTree ID="T0"><CerlAction name="a" label="A"/></BehaviorTree>']
    trees += [f'<BehaviorTree ID="T{i}"><ReactiveSequence><SubTree ID="T{i - 1}"/><SubTree ID="T{i - 1}"/>'
              f"</ReactiveSequence></BehaviorTree>" for i in range(1, 40)]
    xml = f'<root BTCPP_format="4" main_tree_to_execute="T39">{"".join(trees)}</root>'
    with pytest.raises(TreeError, match="more than 100000 nodes once SubTrees are inlined"):
        from_xml(xml)


def test_load_xml_names_a_missing_file(tmp_path):
    with pytest.raises(TreeError, match="nope.xml: no such file"):
        load_xml(tmp_path / "nope.xml")



