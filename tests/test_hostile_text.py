"""Hostile text and JSON in tree files: refused at parse time in one line naming the JSON path, so
that nothing printing a tree later (cerl-check's counterexample, cerl-run --json, cerl-export)
can crash on a lone surrogate or let a newline or terminal escape forge a line."""

import json
import subprocess
import sys

import pytest

from cerl_deploy import safe_json
from cerl_deploy.errors import TreeError
from cerl_deploy.tree import TreeSpec

BIG = "9" * 5000  # past Python's 4,300-digit int-string limit


def tree(name='"Go"', query='"Is it clear?"', extra=""):
    return ('{"type": "selector", "name": "Root", "children": ['
            '{"type": "sequence", "name": "S", "children": ['
            f'{{"type": "condition", "name": {name}, "function": {query}{extra}}},'
            '{"type": "action", "name": "A", "function": "GO"}]},'
            '{"type": "action", "name": "B", "function": "WAIT"}]}')


def one_line(exc) -> str:
    text = str(exc.value)
    assert "\n" not in text and text.isprintable(), repr(text)
    return text


HOSTILE_TEXT = ["\\ud800", "a\\udfffb", "two\\nlines", "cr\\r", "esc\\u001b[2J", "bell\\u0007", "c1\\u009b31m",
                "line\\u2028sep", "bidi\\u202eoverride", "nul\\u0000"]


@pytest.mark.parametrize("text", HOSTILE_TEXT)
@pytest.mark.parametrize("field", ["name", "function"])
def test_hostile_names_and_queries_are_refused_with_the_json_path(text, field):
    value = json.dumps(json.loads(f'"{text}"'))  # as a file would hold it (escaped, or raw)
    source = tree(**({"name": value} if field == "name" else {"query": value}))
    with pytest.raises(TreeError) as exc:
        TreeSpec.from_json(source, "t.json")
    message = one_line(exc)
    assert message.startswith(f"t.json: $.children[0].children[0].{field}: ")
    assert "surrogate" in message or "control character" in message


@pytest.mark.parametrize("text", ["\u00e9t\u00e9 \U0001F600", "tab-free \u4e2d\u6587", "emoji \U0001F468\u200d\U0001F469"])
def test_printable_unicode_is_fine(text):
    spec = TreeSpec.from_json(tree(name=json.dumps(text), query=json.dumps(text + "?")))
    assert spec.conditions[0].name == text and spec.vocabulary == (text + "?",)
    assert json.loads(spec.canonical_json())  # serialises


@pytest.mark.parametrize("doc", [
    tree(name=BIG),
    tree(extra=f', "n": {BIG}'),
    tree(extra=', "n": NaN'),
    tree(extra=', "n": -Infinity'),
    tree(extra=', "n": 1e400'),
    "[" * 100_000,
    '{"a": ' * 50_000,
])
def test_hostile_json_goes_down_the_json_error_path(doc):
    with pytest.raises(TreeError) as exc:
        TreeSpec.from_json(doc, "t.json")
    assert "invalid JSON" in one_line(exc)


def test_a_hostile_key_is_escaped_in_the_path():
    with pytest.raises(TreeError) as exc:
        TreeSpec.from_json(tree(extra=', "bad\\nkey\\u001b[2J": 1'), "t.json")
    assert '$.children[0].children[0]["bad\\nkey\\u001b[2J"]: unknown key' in one_line(exc)
    with pytest.raises(TreeError) as exc:
        TreeSpec.from_json(tree(name='"\\ud800"').replace('"type": "selector"', '"type": "\\u001b[31m"'), "t.json")
    assert "unknown node type '\\x1b[31m'" in one_line(exc)


@pytest.mark.parametrize("text", HOSTILE_TEXT[:5])
def test_cerl_check_prints_one_line_and_exits_2(tmp_path, text):
    path = tmp_path / "t.json"
    path.write_text(tree(name=f'"{text}"'), encoding="utf-8")
    proc = subprocess.run([sys.executable, "-m", "cerl_deploy.cli.check", str(path)], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2 and proc.stdout == ""
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"Error: {path}: $.children[0].children[0].name: ")


def test_safe_json_limits():
    assert safe_json.loads("[" * 512 + "]" * 512)
    with pytest.raises(json.JSONDecodeError, match="nested more than 512"):
        safe_json.loads("[" * 513 + "]" * 513)
    assert safe_json.loads("9" * 4300) == int("9" * 4300)
    with pytest.raises(json.JSONDecodeError, match="4301 digits"):
        safe_json.loads("-" + "9" * 4301)
    assert safe_json.nesting_depth({"a": [1, {"b": []}]}) == 4 and safe_json.nesting_depth(7) == 0
    assert safe_json.json_path_key("$", "ok_key") == "$.ok_key"
    assert safe_json.json_path_key("$", "a b\n") == '$["a b\\n"]'
