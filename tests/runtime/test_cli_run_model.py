"""``cerl-run`` in model mode: episodes, decision accuracy, JSON, Chrome trace, bad input."""

import json
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from cerl_deploy.cli.run import main
from cerl_deploy.tasks import make_env
from cerl_deploy.tasks.episodes import EVAL_SEED_BASE, run_episodes
from cerl_deploy.runtime import Runtime
from cerl_deploy.tree import TreeSpec
from tests.helpers.trees import TREES
from tests.helpers.toy_onnx import toy_model, write_toy_model

SIDE = 32
NUMBERLINE = TREES / "numberline.json"


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture
def numberline_model(tmp_path):
    spec = TreeSpec.load(NUMBERLINE)
    return write_toy_model(tmp_path / "m.onnx", spec.vocabulary, SIDE, task="numberline",
                           tree_sha256=spec.sha256, seed=1)


def assert_one_line_exit_2(result, *fragments):
    assert result.exit_code == 2, result.output
    assert isinstance(result.exception, SystemExit)
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), result.output
    for f in fragments:
        assert f in lines[0], lines[0]
    return lines[0]


def test_model_mode_end_to_end(numberline_model, tmp_path):
    out = tmp_path / "report.json"
    result = run("--tree", NUMBERLINE, "--model", numberline_model, "--episodes", 6, "--json", out, "--node-profile")
    assert result.exit_code == 0, result.output
    text = result.output
    assert "latency measured with node profiling (--node-profile)" in text  # the latency says how it was measured
    assert text.startswith("numberline | tree ") and "(fused)" in text and "image 32x32" in text
    for row in ("success rate", "decision accuracy", "mean return", "mean length", "latency per tick (ms)",
                "mean tick per episode (ms)", "condition node (us)"):
        assert row in text
    assert "note: the tree differs" not in text
    data = json.loads(out.read_text())
    assert data["env"] == "numberline" and data["mode"] == "fused" and data["image_size"] == SIDE
    assert set(data["latency_ms"]) == {"total", "model", "tree", "rest", "env_step"}
    for seg in data["latency_ms"].values():
        assert set(seg) == {"p50", "p90", "p99", "max", "mean", "n"}
    assert len(data["per_episode"]) == 6 and all("latency_ms" in e for e in data["per_episode"])
    assert data["model_metadata"]["task"] == "numberline"

    # the figures agree with an independent replay: same seeds, same model, the oracle by hand
    spec = TreeSpec.load(NUMBERLINE)
    rt = Runtime.from_files(tree=spec, model=numberline_model)
    env = make_env("numberline", image_size=SIDE)
    agree = total = successes = ticks = 0
    distinct = {}
    for i in range(6):
        obs, _ = env.reset(seed=EVAL_SEED_BASE + i)
        done, info = False, {}
        while not done:
            d = rt.step(obs)
            for v in d.visits:
                agrees = v.decision == env.answer(spec.vocabulary[v.query_id])
                agree += agrees
                total += 1
                distinct[obs.tobytes(), v.query_id] = agrees
            obs, _, term, trunc, info = env.step(env.action_index(d.action))
            done = term or trunc
            ticks += 1
        successes += info["success"]
    assert data["decision_accuracy"] == pytest.approx(agree / total)
    assert data["distinct_decision_accuracy"] == pytest.approx(sum(distinct.values()) / len(distinct))
    assert data["success_rate"] == pytest.approx(successes / 6)
    assert data["mean_length"] == pytest.approx(ticks / 6)
    nodes = {n["node_id"]: n for n in data["nodes"]}
    assert sum(n["calls"] for n in nodes.values()) == total
    assert all(n["latency_ms"]["n"] == n["calls"] for n in nodes.values())


def test_lazy_mode_env_override_and_threads(numberline_model):
    result = run("--tree", NUMBERLINE, "--model", numberline_model, "--episodes", 2, "--mode", "lazy",
                 "--env", "numberline", "--threads", 2, "--threshold", 0.3)
    assert result.exit_code == 0, result.output
    assert "(lazy)" in result.output


def test_latency_is_measured_as_embedded_by_default(numberline_model, tmp_path):
    """Without --node-profile the runtime reuses remembered traversals, as an embedder's does: the
    heading says so, no node is timed, and the JSON records the mode."""
    out = tmp_path / "r.json"
    result = run("--tree", NUMBERLINE, "--model", numberline_model, "--episodes", 2, "--json", out)
    assert result.exit_code == 0, result.output
    assert "latency measured as embedded: traversal cache on, no node profiling\nlatency per tick (ms)" in result.output
    data = json.loads(out.read_text())
    assert data["node_profile"] is False
    assert all(n["latency_ms"].get("n", 0) == 0 for n in data["nodes"])


def test_expert_mode_unchanged(tmp_path):
    out = tmp_path / "r.json"
    result = run("--tree", NUMBERLINE, "--env", "numberline", "--episodes", 3, "--image-size", 32, "--json", out)
    assert result.exit_code == 0, result.output
    assert "expert oracle" in result.output and "success rate        100.00 %" in result.output
    assert "decision accuracy" not in result.output
    data = json.loads(out.read_text())
    assert data["expert"] == "oracle" and data["success_rate"] == 1.0 and data["decision_accuracy"] is None
    # 3/3 successes: Wilson 95% [3 / (3 + z^2), 1] = [0.4385, 1]
    assert "95% CI [43.9, 100.0] (Wilson, 3 episodes)" in result.output
    assert data["success_ci95"] == pytest.approx([0.43850, 1.0], abs=1e-5)


def test_chrome_trace(numberline_model, tmp_path):
    trace = tmp_path / "trace.json"
    out = tmp_path / "r.json"
    result = run("--tree", NUMBERLINE, "--model", numberline_model, "--episodes", 3, "--trace", trace, "--json", out,
                 "--node-profile")  # the condition spans need per-node times
    assert result.exit_code == 0, result.output
    data = json.loads(trace.read_text())
    events = data["traceEvents"]
    ticks = [e for e in events if e["name"] == "tick"]
    report = json.loads(out.read_text())
    assert len(ticks) == sum(e["length"] for e in report["per_episode"])
    assert len([e for e in events if e.get("cat") == "episode"]) == 3
    assert len([e for e in events if e["name"] == "env_step"]) == len(ticks)
    conditions = [e for e in events if e.get("cat") == "condition"]
    assert len(conditions) == sum(n["calls"] for n in report["nodes"])
    for e in events:
        if e["ph"] == "X":
            assert e["dur"] >= 0 and e["ts"] >= 0 and {"pid", "tid"} <= set(e)
    # every model/tree/condition event lies inside a tick
    spans = sorted((t["ts"], t["ts"] + t["dur"]) for t in ticks)
    for e in events:
        if e.get("cat") in ("model", "tree", "condition"):
            assert any(s - 1e-3 <= e["ts"] and e["ts"] + e["dur"] <= f + 1e-3 for s, f in spans), e


def test_trace_expert_mode(tmp_path):
    trace = tmp_path / "t.json"
    result = run("--tree", NUMBERLINE, "--env", "numberline", "--episodes", 2, "--image-size", 32, "--trace", trace)
    assert result.exit_code == 0, result.output
    assert json.loads(trace.read_text())["otherData"]["mode"] == "oracle"


# --- bad input: one line, exit 2 ---------------------------------------------------------------
def test_missing_onnx(tmp_path):
    missing = tmp_path / "nope.onnx"
    assert_one_line_exit_2(run("--tree", NUMBERLINE, "--model", missing), f"{missing}: no such file")


def test_corrupt_onnx(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x08\x07garbage" * 50)
    assert_one_line_exit_2(run("--tree", NUMBERLINE, "--model", bad), f"{bad}: not a loadable ONNX model")


def test_onnx_without_metadata(tmp_path):
    plain = tmp_path / "plain.onnx"
    plain.write_bytes(toy_model(TreeSpec.load(NUMBERLINE).vocabulary, SIDE, with_metadata=False).SerializeToString())
    assert_one_line_exit_2(run("--tree", NUMBERLINE, "--model", plain), "lacks the metadata cerl.format_version")


def test_tree_query_missing_from_vocabulary(tmp_path):
    path = write_toy_model(tmp_path / "m.onnx", ["Is current position less than target?", "Unrelated?"], SIDE,
                           task="numberline")
    line = assert_one_line_exit_2(run("--tree", NUMBERLINE, "--model", path),
                                  "lacks 1 of the 2 queries", "'Is current position greater than target?'")
    assert "'Is current position less than target?'" not in line


def test_image_size_mismatch(numberline_model):
    assert_one_line_exit_2(run("--tree", NUMBERLINE, "--model", numberline_model, "--image-size", 64),
                           "--image-size 64 does not match the model, which takes 32x32 images")


def test_no_task_in_metadata(tmp_path):
    path = write_toy_model(tmp_path / "m.onnx", TreeSpec.load(NUMBERLINE).vocabulary, SIDE)
    assert_one_line_exit_2(run("--tree", NUMBERLINE, "--model", path), "names no task", "pass --env")


@pytest.mark.parametrize("args,fragment", [
    (["--expert", "oracle"], "not both"),
    (["--bundle", "x.cerl"], "--model and --bundle both give a model"),
])
def test_conflicting_options(numberline_model, args, fragment):
    assert_one_line_exit_2(run("--tree", NUMBERLINE, "--model", numberline_model, *args), fragment)


def test_model_without_tree(numberline_model):
    assert_one_line_exit_2(run("--model", numberline_model), "--model needs --tree")


def test_console_script_has_no_traceback(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"junk")
    proc = subprocess.run([sys.executable, "-m", "cerl_deploy.cli.run", "--tree", str(NUMBERLINE), "--model", str(bad)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().startswith(f"Error: {bad}: not a loadable ONNX model")
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr + proc.stdout


def test_run_episodes_accepts_a_runtime_directly(numberline_model):
    spec = TreeSpec.load(NUMBERLINE)
    rt = Runtime.from_files(tree=spec, model=numberline_model)
    env = make_env("numberline", image_size=SIDE)
    seen = []
    report = run_episodes(env, spec, rt, 2, check_oracle=True, hooks=[seen.append])
    assert len(seen) == sum(e.length for e in report.episodes)
    assert [r.tick for r in seen] == list(range(len(seen)))
    assert all(isinstance(r.obs, np.ndarray) and r.oracle is not None for r in seen)
    assert report.decision_accuracy is not None and 0 <= report.decision_accuracy <= 1


def test_a_pool_of_envs_plays_the_same_episodes_as_one_env(numberline_model):
    # one step_batch call per step of the pool; each episode keeps its seed, so its play
    spec = TreeSpec.load(NUMBERLINE)
    rt = Runtime.from_files(tree=spec, model=numberline_model)
    one = run_episodes(make_env("numberline", image_size=SIDE), spec, rt, 7, check_oracle=True)
    pool = [make_env("numberline", image_size=SIDE) for _ in range(3)]
    batches = []
    step_batch = rt.step_batch
    rt.step_batch = lambda images: batches.append(len(images)) or step_batch(images)
    seen = []
    pooled = run_episodes(pool, spec, rt, 7, check_oracle=True, hooks=[seen.append])
    fields = lambda r: [(e.seed, e.success, e.episode_return, e.length, e.conditions, e.decisions_checked,
                         e.decisions_agreed) for e in r.episodes]  # noqa: E731
    assert fields(pooled) == fields(one) and [e.seed for e in pooled.episodes] == sorted(e.seed for e in one.episodes)
    assert dict(pooled.node_calls) == dict(one.node_calls) and pooled.pair_agreed == one.pair_agreed
    assert pooled.decision_accuracy == one.decision_accuracy
    assert max(batches) == 3 and sum(batches) == sum(e.length for e in one.episodes) == len(seen)
    assert pooled.decide_s > 0


# --- the tree is checked before the first episode; what cerl-run opens, it closes --------------
DEAD_END = {"type": "selector", "name": "Root", "children": [
    {"type": "sequence", "name": "Right", "children": [
        {"type": "condition", "name": "Less", "function": "Is current position less than target?"},
        {"type": "action", "name": "R", "function": "MOVE_RIGHT"}]},
    {"type": "sequence", "name": "Left", "children": [
        {"type": "condition", "name": "Greater", "function": "Is current position greater than target?"},
        {"type": "action", "name": "L", "function": "MOVE_LEFT"}]}]}


@pytest.mark.parametrize("with_model", [False, True])
def test_a_tree_that_can_dead_end_fails_before_any_episode(tmp_path, track_envs, with_model):
    tree = tmp_path / "dead_end.json"
    tree.write_text(json.dumps(DEAD_END))
    import cerl_deploy.cli.run as run_module

    opened = track_envs(run_module)
    args = ["--model", write_toy_model(tmp_path / "m.onnx", TreeSpec.load(tree).vocabulary, SIDE, task="numberline")
            ] if with_model else ["--env", "numberline", "--image-size", SIDE]
    result = run("--tree", tree, *args, "--episodes", 3)
    assert result.exit_code == 1, result.output  # what cerl-check gives such a tree
    assert isinstance(result.exception, SystemExit)
    assert result.output.strip() == (
        f"Error: {tree}: a tick can end without an action (when $.children[0].children[0]=False, "
        f"$.children[1].children[0]=False); cerl-check {tree} prints the counterexample, --no-check runs it anyway")
    assert opened == []  # refused before the env was even made
    anyway = run("--tree", tree, *args, "--episodes", 3, "--no-check")
    assert "cerl-check" not in anyway.output and len(opened) == 1  # the episodes were started


def test_the_env_is_closed_after_a_run_and_after_an_error(tmp_path, track_envs):
    import cerl_deploy.cli.run as run_module

    closed = track_envs(run_module)
    assert run("--tree", NUMBERLINE, "--env", "numberline", "--episodes", 1, "--image-size", SIDE).exit_code == 0
    tree = tmp_path / "t.json"
    tree.write_text(json.dumps({"type": "action", "name": "a", "function": "JUMP"}))
    assert_one_line_exit_2(run("--tree", tree, "--env", "numberline", "--image-size", SIDE), "JUMP")
    assert [env.closed for env in closed] == [True, True]


def test_the_vlm_client_is_closed_when_setting_up_the_expert_fails(monkeypatch, track_envs):
    from cerl_deploy.errors import CerlError
    from cerl_deploy.experts.vlm import client, expert

    import cerl_deploy.cli.run as run_module

    closed = track_envs(run_module)
    clients = []
    monkeypatch.setattr(client.VLMClient, "close", lambda self: clients.append(self))

    def refuse(self, *args, **kwargs):
        raise CerlError("no answerer today")

    monkeypatch.setattr(expert.VLMExpert, "__init__", refuse)
    result = run("--tree", NUMBERLINE, "--env", "numberline", "--image-size", SIDE, "--expert", "vlm",
                 "--vlm-base-url", "http://127.0.0.1:9", "--vlm-model", "m")
    assert_one_line_exit_2(result, "no answerer today")
    assert len(clients) == 1 and [env.closed for env in closed] == [True]
