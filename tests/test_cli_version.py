"""Every command-line tool answers ``--version`` with its name and the package's version."""

import importlib

import pytest
from click.testing import CliRunner

import cerl_deploy

TOOLS = {
    "cerl-check": "cerl_deploy.cli.check", "cerl-run": "cerl_deploy.cli.run", "cerl-bench": "cerl_deploy.cli.bench",
    "cerl-tree": "cerl_deploy.cli.tree", "cerl-export": "exporters.cli", "cerl-train": "training.cli",
    "cerl-label": "training.label", "cerl-sweep": "training.sweep_cli", "cerl-diagnose": "training.diagnose_cli",
}


def test_every_console_script_is_listed():
    import tomllib
    from pathlib import Path

    scripts = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"]["scripts"]
    assert set(scripts) == set(TOOLS) and all(scripts[t].split(":")[0] == m for t, m in TOOLS.items())


@pytest.mark.parametrize("tool", sorted(TOOLS))
def test_version(tool):
    if TOOLS[tool].split(".")[0] in ("training", "exporters"):
        pytest.importorskip("torch")  # the [train] tools
    main = importlib.import_module(TOOLS[tool]).main
    result = CliRunner().invoke(main, ["--version"])
    assert result.exit_code == 0, result.output
    assert result.output == f"{tool} {cerl_deploy.__version__}\n"
