import subprocess
import sys

import pytest
from click.testing import CliRunner

from cerl_deploy.cli.check import main
from tests.helpers.trees import TREE_FILES, TREES
from tests.test_tree import BAD
from tests.helpers.trees import act, cond, node


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_all_paper_trees_pass():
    result = run(*TREE_FILES)
    assert result.exit_code == 0, result.output
    assert result.output.count("ok: every tick ends at exactly one action") == len(TREE_FILES)
    assert "frozenlake.json: 18 nodes, 8 conditions, 8 distinct queries, 5 actions (4 distinct)" in result.output


@pytest.mark.parametrize("tree,env", [("frozenlake.json", "frozenlake-8x8"), ("numberline.json", "numberline"),
                                      ("babyai_pickup.json", "babyai-pickup")])
def test_trees_fit_their_envs(tree, env):
    result = run(TREES / tree, "--env", env)
    assert result.exit_code == 0, result.output
    assert f"fits {env}" in result.output


def test_wrong_env_fails_on_labels_and_queries():
    result = run(TREES / "numberline.json", "--env", "blackjack")
    assert result.exit_code == 1
    assert "$.children[0].children[1].function: blackjack has no action 'MOVE_RIGHT'" in result.output
    assert "blackjack's oracle cannot answer 'Is current position less than target?'" in result.output


def test_dead_end_prints_a_counterexample(write_tree):
    path = write_tree(node("selector", node("sequence", cond("Is it raining?"), act("OPEN")),
                           node("sequence", cond("Is it sunny?"), act("HAT"))))
    result = run(path)
    assert result.exit_code == 1
    assert "FAIL: a tick can end without an action" in result.output
    assert "'Is it raining?' ($.children[0].children[0]) = False" in result.output
    assert "-> no action (root FAILURE)" in result.output


def test_unreachable_is_a_warning_not_a_failure(write_tree):
    result = run(write_tree(node("selector", act("X"), node("sequence", cond("a"), act("Y"), name="Late"))))
    assert result.exit_code == 0
    assert "warning: unreachable sequence 'Late' at $.children[1]" in result.output


@pytest.mark.parametrize("case", BAD, ids=list(BAD))
def test_bad_input_is_one_line_exit_2(case, write_tree):
    content, place, _ = BAD[case]
    path = write_tree(content)
    result = run(path)
    assert result.exit_code == 2 and isinstance(result.exception, SystemExit)
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"Error: {path}: {place}: "), result.output


def test_console_script_has_no_traceback(write_tree):
    path = write_tree('{"type": "selector", "name": "R", "children": [}')
    proc = subprocess.run([sys.executable, "-m", "cerl_deploy.cli.check", str(path)], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"Error: {path}: line 1 column 48: invalid JSON: Expecting value"
    assert "Traceback" not in proc.stderr + proc.stdout


@pytest.mark.parametrize("opening", ["[", '{"a":'])
def test_deeply_nested_json_is_one_line_exit_2(write_tree, opening):
    # json recurses once per level: this many levels raise RecursionError inside json.loads
    path = write_tree(opening * 100_000)
    proc = subprocess.run([sys.executable, "-m", "cerl_deploy.cli.check", str(path)], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip() == (f"Error: {path}: line 1 column 1: invalid JSON: nested too deeply to parse "
                                   "(more than 512 levels)")
    assert "Traceback" not in proc.stderr + proc.stdout
