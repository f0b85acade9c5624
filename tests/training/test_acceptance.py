"""The training issue's acceptance figures, with the CPU profile and the oracle expert (slow: minutes).

The thresholds are the issue's; the runs are the commands its filer runs, seed 0, on whatever
threads the machine gives (the figures in the README were measured on two cores).
"""

import json
import time

import pytest
from click.testing import CliRunner

from training.cli import main

pytestmark = pytest.mark.slow


def run(out, *args) -> dict:
    start = time.perf_counter()
    result = CliRunner().invoke(main, ["--out", str(out), "--quiet", *args])
    assert result.exit_code == 0, result.output
    report = json.loads((out / "report.json").read_text())
    print(f"{' '.join(args)}: {report['success_rate']:.0%} success, {report['decision_accuracy']:.2%} decision "
          f"accuracy, {time.perf_counter() - start:.0f} s")
    return report


def test_cerl_on_frozenlake_4x4_with_1000_labels(tmp_path):
    report = run(tmp_path / "cerl", "--env", "frozenlake-4x4", "--method", "cerl", "--budget", "1000", "--seed", "0")
    assert report["labels_spent"] == 1000
    assert report["success_rate"] >= 0.95
    assert report["decision_accuracy"] >= 0.90


@pytest.mark.parametrize("method", ["bc", "cerl"])
def test_numberline_is_solved(tmp_path, method):
    report = run(tmp_path / method, "--env", "numberline", "--method", method, "--seed", "0")
    assert report["success_rate"] == 1.0
    assert report["decision_accuracy"] == 1.0
