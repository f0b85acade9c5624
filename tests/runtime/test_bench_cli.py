"""``cerl-bench``: one interleaved run, ratios printed and written; bad observations; the example."""

import json
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from cerl_deploy.cli.bench import main
from cerl_deploy.tree import TreeSpec
from tests.helpers.trees import ROOT, TREES
from tests.helpers.toy_onnx import write_toy_model

SIDE = 16
FAST = ["--rounds", "1", "--round-time", "0.01", "--frames", "24", "--batch-sizes", "1,4"]


@pytest.fixture
def files(tmp_path):
    spec = TreeSpec.load(TREES / "frozenlake.json")
    model = write_toy_model(tmp_path / "m.onnx", spec.vocabulary, SIDE, task="frozenlake-4x4")
    int8 = write_toy_model(tmp_path / "m8.onnx", spec.vocabulary, SIDE, task="frozenlake-4x4", precision="int8")
    return TREES / "frozenlake.json", model, int8


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_bench_prints_and_writes_the_ratios(files, tmp_path):
    tree, model, int8 = files
    out, obs = tmp_path / "bench.json", tmp_path / "obs.npy"
    result = run("--tree", tree, "--model", model, "--int8", int8, *FAST, "--json", out, "--save-observations", obs)
    assert result.exit_code == 0, result.output
    text = result.output
    assert "frames of frozenlake-4x4 oracle rollouts" in text
    for fragment in ("fused tick / bare session.run", "lazy tick / fused tick", "decisions identical: yes",
                     "tree traversal + bookkeeping", "threads=0 (all", "int8 tick / fp32 tick",
                     "per image, batch 4", "cold start (Runtime.load -> first action)", "resident memory"):
        assert fragment in text, fragment
    data = json.loads(out.read_text())
    r = data["ratios"]
    assert {"fused_over_bare", "lazy_over_fused", "tree_overhead_us", "int8_over_fp32",
            "all_threads_over_configured", "per_image_batch4_over_batch1"} <= set(r)
    assert all(np.isfinite(v) and v > 0 for v in r.values())
    assert data["decisions_identical_fused_lazy"] is True
    assert data["cold_start"]["cold_start_s"] > 0 and data["cold_start"]["rss_loaded_mb"] > 0
    assert np.load(obs).shape == (24, SIDE, SIDE, 3)

    # the saved observations replay as recorded ones
    again = run("--tree", tree, "--model", model, "--observations", obs, *FAST, "--no-cold-start")
    assert again.exit_code == 0, again.output
    assert f"24 recorded observations from {obs}" in again.output
    assert "cold start" not in again.output


def test_random_observations_without_env(tmp_path):
    model = write_toy_model(tmp_path / "m.onnx", ["a", "b"], SIDE)  # no cerl.task
    tree = tmp_path / "t.json"
    tree.write_text(json.dumps({"type": "selector", "name": "R", "children": [
        {"type": "sequence", "name": "S", "children": [{"type": "condition", "name": "A", "function": "a"},
                                                        {"type": "action", "name": "X", "function": "X"}]},
        {"type": "action", "name": "Y", "function": "Y"}]}))
    result = run("--tree", tree, "--model", model, *FAST, "--no-cold-start")
    assert result.exit_code == 0, result.output
    assert "24 random images" in result.output


@pytest.mark.parametrize("array,fragment", [
    (np.zeros((4, SIDE, SIDE + 1, 3), np.uint8), "shape (4, 16, 17, 3)"),
    (np.zeros((4, SIDE, SIDE, 3), np.float32), "dtype float32"),
])
def test_bad_observations_are_one_line_exit_2(files, tmp_path, array, fragment):
    tree, model, _ = files
    obs = tmp_path / "obs.npy"
    np.save(obs, array)
    result = run("--tree", tree, "--model", model, "--observations", obs, *FAST)
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"Error: {obs}: image of ") and fragment in lines[0], result.output


def test_bench_bad_input(files, tmp_path):
    tree, model, _ = files
    junk = tmp_path / "junk.npy"
    junk.write_bytes(b"nope")
    for args, fragment in [
        (["--tree", tree], "give --bundle, or --tree and --model"),
        (["--tree", tree, "--model", tmp_path / "none.onnx"], "no such file"),
        (["--tree", tree, "--model", model, "--observations", junk], "not a .npy/.npz array file"),
    ]:
        result = run(*args)
        assert result.exit_code == 2, result.output
        assert len(result.output.strip().splitlines()) == 1 and fragment in result.output


def test_embedding_example_runs(files, tmp_path):
    tree, model, _ = files
    rrd = tmp_path / "loop.rrd"
    script = ROOT / "examples" / "embed_agent_loop.py"
    env = {"RERUN_ANALYTICS": "false", "PATH": "/usr/bin:/bin"}
    one = subprocess.run([sys.executable, str(script), "--tree", str(tree), "--model", str(model), "--steps", "5",
                          "--rerun", str(rrd)], capture_output=True, text=True, timeout=60, env=env)
    assert one.returncode == 0, one.stderr
    assert "tick 0:" in one.stdout and "robot-0:" in one.stdout and "latency per tick (ms)" in one.stdout
    assert rrd.stat().st_size > 0
    many = subprocess.run([sys.executable, str(script), "--tree", str(tree), "--model", str(model), "--steps", "3",
                           "--agents", "3"], capture_output=True, text=True, timeout=60, env=env)
    assert many.returncode == 0, many.stderr
    assert "robot-2:" in many.stdout and "[batch of 3]" in many.stdout
    bad = subprocess.run([sys.executable, str(script), "--tree", str(tree), "--model", str(tmp_path / "x.onnx")],
                         capture_output=True, text=True, timeout=60, env=env)
    assert bad.returncode == 2 and bad.stderr.startswith("Error: ") and "Traceback" not in bad.stderr


@pytest.mark.parametrize("outcome, error", [
    ("timeout", "no first action within 120 s"),
    ("", "the measuring interpreter printed no figures"),
    ("loading...\n", "the measuring interpreter printed no figures (last line: 'loading...')"),
])
def test_cold_start_failures_are_reported_not_raised(monkeypatch, outcome, error):
    from cerl_deploy import benchmark

    def fake_run(cmd, **kwargs):
        if outcome == "timeout":
            raise subprocess.TimeoutExpired(cmd, kwargs["timeout"])
        return subprocess.CompletedProcess(cmd, 0, stdout=outcome, stderr="")

    monkeypatch.setattr(benchmark.subprocess, "run", fake_run)
    result = benchmark.measure_cold_start({"bundle": "x.cerl"}, threads=1)
    assert result == {"error": error}  # the form format_benchmark prints as "cold start: failed (...)"


def test_generated_observations_close_their_env(track_envs, tmp_path):
    from cerl_deploy import tasks
    from cerl_deploy.tasks.episodes import oracle_observations

    made = track_envs(tasks)  # oracle_observations imports make_env when called
    spec = TreeSpec.load(TREES / "frozenlake.json")
    obs, _ = oracle_observations(spec, "frozenlake-4x4", 5, SIDE)
    assert obs.shape == (5, SIDE, SIDE, 3) and [env.closed for env in made] == [True]
