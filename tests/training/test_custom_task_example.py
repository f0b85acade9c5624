"""examples/custom_task/README.md, both roads, with tiny settings: env -> bundle -> run, and frames -> bundle."""

import json
import runpy
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from cerl_deploy.cli.check import main as check_main
from cerl_deploy.cli.run import main as run_main
from exporters.cli import main as export_main
from training.cli import main as train_main
from training.label import main as label_main

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "custom_task"
ENV = ["--env", "courier:CourierEnv", "--obs-key", "camera", "--action-map", "action_map.json", "--oracle", "courier:truth"]
EXPORT_TINY = ["--parity-samples", "8", "--calibration-samples", "8", "--probe-samples", "4", "--bench-repeats", "0"]


@pytest.fixture
def in_example(monkeypatch):
    monkeypatch.chdir(EXAMPLE)  # as the README runs it: from the example's folder


def invoke(command, args):
    result = CliRunner().invoke(command, args)
    assert result.exit_code == 0, result.output
    return result.output


def test_env_road_to_a_bundle_and_a_run(in_example, tmp_path):
    assert "fits courier:CourierEnv" in invoke(check_main, ["tree.json", *ENV])
    run = tmp_path / "courier"
    out = invoke(train_main, [*ENV, "--tree", "tree.json", "--method", "cerl", "--budget", "40", "--image-size", "16",
                              "--iterations", "1", "--rollout-steps", "16", "--num-envs", "2", "--sup-epochs", "1",
                              "--eval-episodes", "2", "--precision", "fp32", "--quiet", "--out", str(run)])
    assert "cerl on courier:CourierEnv" in out and "labels spent         40" in out
    invoke(export_main, [str(run / "model.pt"), "--bundle", str(run / "courier.cerl"), *EXPORT_TINY])
    out = invoke(run_main, ["--bundle", str(run / "courier.cerl"), *ENV, "--episodes", "2", "--json", str(tmp_path / "r.json")])
    assert "success rate" in out and "decision accuracy" in out
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["env"] == "courier:CourierEnv" and report["model_metadata"]["task"] == "courier:CourierEnv"


def test_frames_road_to_a_bundle(in_example, tmp_path, monkeypatch):
    frames, labelled, run = tmp_path / "frames", tmp_path / "labelled", tmp_path / "frames-run"
    monkeypatch.setattr(sys, "argv", ["record_frames.py", *ENV, "--tree", "tree.json", "--episodes", "6", "--labels", "all",
                                      "--out", str(frames)])
    with pytest.raises(SystemExit) as done:
        runpy.run_path(str(EXAMPLE.parent / "record_frames.py"), run_name="__main__")
    assert done.value.code == 0
    assert (frames / "labels.csv").exists() and (frames / "frames.jsonl").exists()
    out = invoke(label_main, [str(frames), "--tree", "tree.json", "--labels", str(frames / "labels.csv"),
                              "--image-size", "16", "--out", str(labelled)])
    assert "imported" in out
    out = invoke(train_main, ["--frames", str(labelled), "--tree", "tree.json", "--method", "bc", "--sup-epochs", "1",
                              "--precision", "fp32", "--quiet", "--out", str(run)])
    assert "held-out accuracy" in out and "Is the parcel east of the courier?" in out
    invoke(export_main, [str(run / "model.pt"), "--bundle", str(run / "courier.cerl"), *EXPORT_TINY])
    out = invoke(run_main, ["--bundle", str(run / "courier.cerl"), *ENV, "--episodes", "2"])
    assert "decision accuracy" in out
