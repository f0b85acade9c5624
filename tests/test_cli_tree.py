"""``cerl-tree``: render (with a tick's path), to-xml / from-xml round trips, schema, errors."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest
from click.testing import CliRunner

from cerl_deploy import __version__
from cerl_deploy.cli.tree import main
from cerl_deploy.tree import TreeSpec
from cerl_deploy.tree_schema import tree_schema
from tests.helpers.trees import TREE_FILES, TREES

NUMBERLINE = TREES / "numberline.json"
LESS, GREATER = "Is current position less than target?", "Is current position greater than target?"


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def assert_one_line_error(result, *fragments):
    assert result.exit_code == 2, result.output
    assert result.output.startswith("Error: ") and result.output.count("\n") == 1, result.output
    assert "Traceback" not in result.output
    for fragment in fragments:
        assert fragment in result.output


def test_version_and_examples_in_help():
    assert run("--version").output == f"cerl-tree {__version__}\n"
    help_text = run("--help").output
    assert "Examples:" in help_text and "cerl-tree to-xml examples/trees/frozenlake.json" in help_text
    for command in ("render", "to-xml", "from-xml", "schema"):
        assert "Example:" in run(command, "--help").output


@pytest.mark.parametrize("path", TREE_FILES, ids=lambda p: p.stem)
def test_render_prints_every_node_with_its_query_or_label(path):
    spec = TreeSpec.load(path)
    result = run("render", path)
    assert result.exit_code == 0, result.output
    assert result.output.count("\n") == len(spec.nodes)
    for node in spec.conditions:
        assert f"--> {node.name}: {node.function}" in result.output
    for node in spec.action_nodes:
        assert f"--> {node.name} => {node.function}" in result.output


def test_render_marks_the_path_of_a_tick():
    result = run("render", NUMBERLINE, "--answers", "[false, true]")
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert f"Check Current Less Than Target: {LESS} [x] -- no" in lines[2]
    assert "--> Execute Move Right => MOVE_RIGHT" == lines[3].strip()  # not reached: no status
    assert f"Check Current Greater Than Target: {GREATER} [o] -- yes" in lines[5]
    assert "Execute Move Left => MOVE_LEFT [o] -- this tick's action" in lines[6]
    assert lines[-1] == "tick: 2 conditions asked; action MOVE_LEFT ('Execute Move Left' at $.children[1].children[1])"


def test_answers_by_query_text_from_a_file(tmp_path):
    answers = tmp_path / "answers.json"
    answers.write_text(json.dumps({LESS: True}))
    result = run("render", NUMBERLINE, "--answers", answers, "--format", "mermaid")
    assert result.exit_code == 0, result.output
    assert "  class n2 yes\n" in result.output and "  class n3 action\n" in result.output
    assert "  class n5 unvisited\n" in result.output
    assert 'n2("yes: Check Current Less Than Target:<br/>Is current position less than target?")' in result.output


@pytest.mark.parametrize("answers,fragments", [
    ('{"Is it raining?": true}', ['--answers: $["Is it raining?"]: not a query of']),
    ("[true]", ["--answers: $: 1 answers for 2 queries"]),
    ('[true, "yes"]', ['--answers: $[1]: expected true or false, got "yes"']),
    (f'{{"{LESS}": false}}', [f"no answer for query 1 '{GREATER}', which this tick asks"]),
    ("[true,", ["--answers: line 1 column 7: invalid JSON"]),
    ("missing.json", ["missing.json: no such file"]),
])
def test_bad_answers_are_one_line_errors(answers, fragments):
    assert_one_line_error(run("render", NUMBERLINE, "--answers", answers), *fragments)


@pytest.mark.skipif(shutil.which("dot") is None, reason="Graphviz dot is not installed")
def test_dot_is_accepted_by_graphviz_and_svg_is_written(tmp_path):
    dot = run("render", TREES / "ezpoints.json", "--format", "dot", "--answers", json.dumps([False] * 15))
    assert dot.exit_code == 0, dot.output
    laid_out = subprocess.run(["dot", "-Tsvg"], input=dot.output, capture_output=True, text=True)
    assert laid_out.returncode == 0, laid_out.stderr
    out = tmp_path / "tree.svg"
    result = run("render", NUMBERLINE, "--format", "svg", "-o", out)
    assert result.exit_code == 0, result.output
    assert out.read_text().lstrip().startswith("<?xml") and "<svg" in out.read_text()


def test_svg_without_graphviz_says_what_to_install(monkeypatch):
    monkeypatch.setattr(shutil, "which", lambda name: None)
    assert_one_line_error(run("render", NUMBERLINE, "--format", "svg"), "install graphviz")


@pytest.mark.parametrize("path", TREE_FILES, ids=lambda p: p.stem)
def test_to_xml_and_back_is_exact(path, tmp_path):
    xml, back = tmp_path / "t.xml", tmp_path / "t.json"
    assert run("to-xml", path, "-o", xml).exit_code == 0
    assert f'<BehaviorTree ID="{path.stem}">' in xml.read_text()
    result = run("from-xml", xml, "-o", back)
    assert result.exit_code == 0, result.output
    original = TreeSpec.load(path)
    assert back.read_text() == json.dumps(original.to_dict(), indent=2, ensure_ascii=False) + "\n"
    assert TreeSpec.load(back).canonical_json() == original.canonical_json()


def test_a_bad_xml_file_is_one_line_and_leaves_the_output_alone(tmp_path):
    xml = tmp_path / "bad.xml"
    xml.write_text('<root BTCPP_format="4"><BehaviorTree ID="T"><Repeat/></BehaviorTree></root>')
    out = tmp_path / "keep.json"
    out.write_text("precious")
    assert_one_line_error(run("from-xml", xml, "-o", out),
                          f"{xml}: /root/BehaviorTree[@ID='T']/Repeat: Repeat has no counterpart")
    assert out.read_text() == "precious"


def test_a_bad_tree_file_is_one_line(write_tree):
    path = write_tree({"type": "sequense", "name": "s"})
    assert_one_line_error(run("to-xml", path), f"{path}: $.type: unknown node type")


def test_schema_prints_the_packaged_schema():
    result = run("schema")
    assert result.exit_code == 0
    assert json.loads(result.output) == tree_schema()
    assert tree_schema()["$schema"] == "https://json-schema.org/draft/2020-12/schema"


def test_cerl_tree_never_imports_torch(tmp_path):
    from tests.test_no_torch import BLOCK_TORCH

    script = BLOCK_TORCH + f"""
from cerl_deploy.cli.tree import main
for args in (["render", {str(NUMBERLINE)!r}, "--answers", "[true, false]"],
             ["to-xml", {str(NUMBERLINE)!r}, "-o", {str(tmp_path / "t.xml")!r}], ["schema"]):
    try:
        main(args)
    except SystemExit as exc:
        assert exc.code in (0, None), exc.code
assert not BlockTorch.attempts, BlockTorch.attempts[0]
assert "torch" not in sys.modules
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
