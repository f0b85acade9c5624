"""Reading the verdict: tolerant of fences and prose around the JSON, strict about the verdict."""

import pytest

from cerl_deploy.experts.vlm.parse import UnparseableAnswer, parse_verdict


@pytest.mark.parametrize("text, label", [
    ('{"thought": "the hole is left", "action": "True"}', True),
    ('{"thought": "x", "action": "False"}', False),
    ('```json\n{\n  "thought": "fine",\n  "action": "True"\n}\n```', True),
    ('Sure! Here is my answer:\n```\n{"thought": "no", "action": "False"}\n```\nHope this helps.', False),
    ('{"action": " false ", "thought": "spaces and case"}', False),
    ('{"thought": "json bool", "action": true}', True),
    ('{"Thought": "key case", "Action": "TRUE"}', True),
    ('{"thought": "braces {inside} the text", "action": "True"}', True),
    ('I start with a brace { that is not JSON, then {"thought": "t", "action": "False"}', False),
    ('{"thought": "a", "action": "True"} and again {"thought": "b", "action": "True"}', True),
])
def test_readable_answers(text, label):
    assert parse_verdict(text).label is label


def test_the_thought_is_kept():
    assert parse_verdict('{"thought": "Step 1: read the grid.", "action": "True"}').thought == "Step 1: read the grid."
    assert parse_verdict('{"action": "False"}').thought == ""


@pytest.mark.parametrize("text, reason", [
    ("", "empty"),
    (None, "empty"),
    ("The condition is true.", 'no JSON object with an "action"'),
    ('{"thought": "forgot the verdict"}', 'no JSON object with an "action"'),
    ('{"thought": "t", "action": "Yes"}', '"action" must be "True" or "False"'),
    ('{"thought": "t", "action": "<True or False>"}', '"action" must be "True" or "False"'),
    ('{"thought": "t", "action": 1}', '"action" must be "True" or "False"'),
    ('{"thought": "t", "action": "True",}', 'no JSON object'),  # trailing comma: not JSON
    ("{'thought': 't', 'action': 'True'}", 'no JSON object'),  # single quotes: not JSON
    ('{"action": "True"} no wait {"action": "False"}', "disagree"),
    ('{"action": "True"} {"action": "maybe"}', '"action" must be'),
])
def test_unreadable_answers_are_never_guessed(text, reason):
    with pytest.raises(UnparseableAnswer, match=reason):
        parse_verdict(text)
