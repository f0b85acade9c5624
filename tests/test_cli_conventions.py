"""Every console script keeps the same conventions (issue 22's CLI checklist).

The scripts are read from ``[project.scripts]`` in pyproject.toml, so a new tool is checked without
being listed here. For each command (a group's subcommands too): ``--version`` works, ``--help``
shows an example, every option sits under a heading, ``--threads 0`` is refused, the task is
``--env`` and an output ``-o/--out``, ``--quiet`` exists, and ``--json`` exists where a report is
printed. Then the behaviours behind them: old spellings still work and say so in one line,
``--json`` alone prints one JSON document on stdout, and shell completion is produced.
"""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
import tomllib

import click
import pytest
from click.testing import CliRunner

from cerl_deploy import __version__
from cerl_deploy.cli import ungrouped_options
from tests.helpers.trees import ROOT, TREES

SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
NO_REPORT = {"cerl-tree"}  # prints trees and files, no report: no --json
NO_QUIET = {"cerl-tree schema"}  # prints the schema on stdout and nothing else


def load(entry: str) -> click.Command:
    module, _, attr = entry.partition(":")
    return getattr(importlib.import_module(module), attr)


def commands() -> list[tuple[str, click.Command]]:
    """``(name, command)`` for every script and every subcommand of a script that is a group."""
    found = []
    for script, entry in sorted(SCRIPTS.items()):
        command = load(entry)
        found.append((script, command))
        if isinstance(command, click.Group):
            found += [(f"{script} {name}", sub) for name, sub in sorted(command.commands.items())]
    return found


COMMANDS = commands()
LEAVES = [(name, c) for name, c in COMMANDS if not isinstance(c, click.Group)]
IDS = [name for name, _ in COMMANDS]


def options(command: click.Command) -> dict[str, click.Option]:
    """Every flag spelling of ``command``'s visible options -> the option."""
    return {flag: p for p in command.params if isinstance(p, click.Option) and not p.hidden
            for flag in [*p.opts, *p.secondary_opts]}


def help_text(name: str, command: click.Command) -> str:
    result = CliRunner().invoke(command, ["--help"], prog_name=name, terminal_width=120)
    assert result.exit_code == 0, result.output
    return result.output


def test_every_script_is_walked():
    assert {"cerl-run", "cerl-check", "cerl-bench", "cerl-tree", "cerl-train", "cerl-export", "cerl-label",
            "cerl-sweep"} <= set(SCRIPTS)
    assert "cerl-tree render" in IDS and "cerl-tree to-xml" in IDS


@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_version(script):
    result = CliRunner().invoke(load(SCRIPTS[script]), ["--version"], prog_name=script)
    assert result.exit_code == 0 and result.output.strip() == f"{script} {__version__}", result.output


@pytest.mark.parametrize(("name", "command"), COMMANDS, ids=IDS)
def test_help_has_an_example_that_names_the_tool(name, command):
    text = help_text(name, command)
    assert "Example" in text, f"{name} --help has no Examples block"
    example = text[text.index("Example"):]
    assert name.split()[0] in example or "python -m" in example, example  # a command line, not prose


@pytest.mark.parametrize(("name", "command"), COMMANDS, ids=IDS)
def test_every_option_has_a_heading(name, command):
    """An option no ``option_groups`` pattern claims is listed under "Other options"; this names
    them, so that an option added on another branch gets its heading at merge."""
    missing = ungrouped_options(command)
    assert not missing, f"{name}: options without a heading (add them to its option_groups): {missing}"
    assert "Other options" not in help_text(name, command)


@pytest.mark.parametrize(("name", "command"), LEAVES, ids=[n for n, _ in LEAVES])
def test_threads_must_be_at_least_one(name, command):
    if "--threads" not in options(command):
        pytest.skip(f"{name} has no --threads")
    result = CliRunner().invoke(command, ["--threads", "0"], prog_name=name)
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and "--threads" in lines[0] and "Traceback" not in result.output, result.output


@pytest.mark.parametrize(("name", "command"), LEAVES, ids=[n for n, _ in LEAVES])
def test_one_flag_name_per_concept(name, command):
    flags = options(command)
    assert "--task" not in flags and "--output" not in flags, f"{name}: use --env and -o/--out"
    for flag, option in flags.items():
        if option.name in ("out", "output"):  # the tool's output: -o/--out
            assert option.opts == ["-o", "--out"], f"{name}: {option.opts}"
    env = flags.get("--env")
    if env is not None:
        assert env.name in ("env", "env_name", "task", "tasks")  # the task, by whatever name the code uses
    if "--quiet" not in flags:
        assert name in NO_QUIET, f"{name} has no --quiet"
    else:
        assert "-q" in flags["--quiet"].opts
    if name.split()[0] not in NO_REPORT:
        assert "--json" in flags, f"{name} prints a report but has no --json"


def test_renamed_flags_work_and_say_so_once(tmp_path):
    from cerl_deploy.cli.tree import main as tree_main

    out = tmp_path / "t.xml"
    result = CliRunner().invoke(tree_main, ["to-xml", str(TREES / "numberline.json"), "--output", str(out)])
    assert result.exit_code == 0, result.output
    assert out.read_text().startswith("<?xml")
    deprecations = [line for line in result.stderr.splitlines() if line.startswith("deprecated:")]
    assert deprecations == ["deprecated: --output is now --out (--output goes in the next release)"]


def test_renamed_flag_and_its_new_name_at_once_is_an_error(tmp_path):
    from cerl_deploy.cli.tree import main as tree_main

    result = CliRunner().invoke(tree_main, ["to-xml", str(TREES / "numberline.json"), "--output",
                                            str(tmp_path / "a.xml"), "-o", str(tmp_path / "b.xml")])
    assert result.exit_code == 0  # -o is not the renamed spelling: only --output and --out collide
    assert (tmp_path / "b.xml").read_text().startswith("<?xml") and not (tmp_path / "a.xml").exists()
    result = CliRunner().invoke(tree_main, ["to-xml", str(TREES / "numberline.json"), "--output",
                                            str(tmp_path / "a.xml"), "--out", str(tmp_path / "b.xml")])
    assert result.exit_code == 2 and "--output is the old name of --out: give --out once" in result.output


def test_rename_flags_keeps_values_and_stops_at_double_dash():
    from cerl_deploy.cli import rename_flags

    assert rename_flags(["--task=numberline", "--x", "--", "--task"], {"--task": "--env"}) == [
        "--env=numberline", "--x", "--", "--task"]


def test_check_json_on_stdout_is_one_document():
    from cerl_deploy.cli.check import main

    trees = [str(TREES / "numberline.json"), str(TREES / "frozenlake.json")]
    result = CliRunner().invoke(main, [*trees, "--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)  # the text report went to stderr
    assert [d["tree"] for d in data] == trees and all(d["ok"] for d in data)
    assert data[0]["decision_paths"] >= 1 and "nodes" in result.stderr


def test_check_quiet_prints_only_failures(tmp_path):
    from cerl_deploy.cli.check import main

    result = CliRunner().invoke(main, [str(TREES / "numberline.json"), "--quiet"])
    assert result.exit_code == 0 and result.output == ""


def test_run_json_on_stdout_parses():
    pytest.importorskip("gymnasium")
    from cerl_deploy.cli.run import main

    result = CliRunner().invoke(main, ["--tree", str(TREES / "numberline.json"), "--env", "numberline",
                                       "--episodes", "2", "--image-size", "16", "--json", "--quiet"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["env"] == "numberline" and len(data["per_episode"]) == 2
    assert "success rate" in result.stderr and "success rate" not in result.stdout


def test_shell_completion_source_is_produced():
    """docs/usage.md: ``eval "$(_CERL_CHECK_COMPLETE=bash_source cerl-check)"``."""
    env = {**os.environ, "_CERL_CHECK_COMPLETE": "bash_source", "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-c", "from cerl_deploy.cli.check import main; main(prog_name='cerl-check')"],
                          capture_output=True, text=True, env=env, timeout=60, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert "_cerl_check_completion" in proc.stdout and "complete -o nosort -F" in proc.stdout


def test_verify_bundle_json_holds_the_manifest_and_card(tmp_path):
    from cerl_deploy.bundle import write_bundle
    from cerl_deploy.tree import TreeSpec
    from exporters.cli import main
    from tests.helpers.toy_onnx import toy_model

    spec = TreeSpec.load(TREES / "numberline.json")
    path = tmp_path / "n.cerl"
    model = toy_model(spec.vocabulary, 16, task="numberline", tree_sha256=spec.sha256).SerializeToString()
    write_bundle(path, tree_json=spec.canonical_json(), vocabulary=list(spec.vocabulary), model_onnx=model,
                 info={"precision": "fp32", "task": "numberline"})
    result = CliRunner().invoke(main, ["--verify-bundle", str(path), "--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["valid"] is True and data["queries"] == len(spec.vocabulary)
    assert set(data["manifest"]["members"]) >= {"tree.json", "vocab.json", "model.onnx"}
    assert "valid cerl bundle" in result.stderr


def test_label_import_json_report(tmp_path):
    pytest.importorskip("PIL")
    import numpy as np
    from PIL import Image

    from training.label import main

    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(2):
        Image.fromarray(np.full((8, 8, 3), 60 * i, np.uint8)).save(frames / f"{i}.png")
    spec_query = "Is current position less than target?"
    labels = tmp_path / "l.csv"
    labels.write_text(f"frame,query,answer\n0.png,{spec_query},yes\n1.png,{spec_query},no\n")
    result = CliRunner().invoke(main, [str(frames), "--tree", str(TREES / "numberline.json"), "--labels", str(labels),
                                       "-o", str(tmp_path / "out"), "--image-size", "8", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["imported"] == 2 and report["labels_in_store"] == 2 and report["frames"] == 2
