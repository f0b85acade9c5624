"""Outputs and arguments of every CLI: output paths checked before any work (one line, exit 2),
files written with the umask's mode, click's usage errors in one line with exit code 2."""

import json
import os
import stat
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from cerl_deploy.cli import check_output_path, new_file_mode, write_json
from cerl_deploy.cli.bench import main as bench_main
from cerl_deploy.cli.check import main as check_main
from cerl_deploy.cli.run import main as run_main
from cerl_deploy.errors import CerlError
from tests.helpers.trees import TREES

NUMBERLINE = str(TREES / "numberline.json")
ORACLE = ["--tree", NUMBERLINE, "--env", "numberline", "--image-size", "16"]


def assert_one_line_exit_2(result, *needles):
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), result.output
    assert "Traceback" not in result.output and "Usage:" not in result.output and "Try " not in result.output
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


@pytest.fixture
def a_file(tmp_path):
    path = tmp_path / "plain-file"
    path.write_text("x")
    return path


@pytest.mark.parametrize("option", ["--json", "--trace", "--rerun"])
def test_cerl_run_checks_each_output_path_before_any_episode(tmp_path, a_file, option):
    result = CliRunner().invoke(run_main, [*ORACLE, "--episodes", "1", option, str(a_file / "out.json")])
    assert_one_line_exit_2(result, option, "is a file, not a folder")
    result = CliRunner().invoke(run_main, [*ORACLE, "--episodes", "1", option, str(tmp_path)])
    assert_one_line_exit_2(result, option)  # a folder where a file goes (click's own check, now one line)
    assert "success rate" not in result.output


@pytest.mark.parametrize("args, needle", [
    (["--episodes", "-1"], "--episodes"),
    (["--episodes", "many"], "--episodes"),
    (["--image-size", "99999"], "--image-size"),
    (["--no-such-option"], "--no-such-option"),
    (["--mode", "quantum"], "--mode"),
])
def test_cerl_run_usage_errors_are_one_line(args, needle):
    assert_one_line_exit_2(CliRunner().invoke(run_main, [*ORACLE, *args]), needle)


def test_a_folder_where_a_file_is_expected_is_one_line(tmp_path):
    assert_one_line_exit_2(CliRunner().invoke(run_main, ["--tree", str(tmp_path), "--env", "numberline"]), "--tree")
    assert_one_line_exit_2(CliRunner().invoke(check_main, [str(tmp_path)]))
    assert_one_line_exit_2(CliRunner().invoke(check_main, []), "TREES")
    assert_one_line_exit_2(CliRunner().invoke(bench_main, ["--json", str(tmp_path)]), "--json")


def test_cerl_bench_checks_its_outputs_first(a_file):
    result = CliRunner().invoke(bench_main, ["--tree", NUMBERLINE, "--model", "missing.onnx",
                                             "--json", str(a_file / "x.json")])
    assert_one_line_exit_2(result, "--json", "is a file, not a folder")  # not the missing model: outputs first


def test_outputs_get_the_umask_mode(tmp_path):
    before = os.umask(0o022)
    try:
        assert new_file_mode() == 0o644
        write_json(tmp_path / "a.json", {"a": 1})
        assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == 0o644
        result = CliRunner().invoke(run_main, [*ORACLE, "--episodes", "1", "--json", str(tmp_path / "r.json"),
                                               "--trace", str(tmp_path / "t.json")])
        assert result.exit_code == 0, result.output
        assert stat.S_IMODE((tmp_path / "r.json").stat().st_mode) == 0o644
        assert stat.S_IMODE((tmp_path / "t.json").stat().st_mode) == 0o644
        os.umask(0o077)
        assert new_file_mode() == 0o600
        write_json(tmp_path / "b.json", {"b": 2})
        assert stat.S_IMODE((tmp_path / "b.json").stat().st_mode) == 0o600
    finally:
        os.umask(before)


def test_check_output_path(tmp_path, a_file):
    check_output_path(tmp_path / "new" / "deeper" / "x.json", "--json")  # missing parents are made later
    check_output_path(None, "--json")
    with pytest.raises(CerlError, match="--json .*: is a folder"):
        check_output_path(tmp_path, "--json")
    with pytest.raises(CerlError, match="is a file, not a folder"):
        check_output_path(a_file / "sub" / "x.json", "--json")
    if os.geteuid() != 0:  # root writes anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        with pytest.raises(CerlError, match="cannot write in"):
            check_output_path(locked / "x.json", "--json")
