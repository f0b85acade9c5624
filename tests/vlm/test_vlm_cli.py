"""``cerl-train`` and ``cerl-run`` with ``--expert vlm`` against the local server: the same training
as with the oracle, a clean stop when the server stays down, and a killed run resumed without
paying for any label twice."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
from click.testing import CliRunner

from cerl_deploy.cli.run import main as run_main
from cerl_deploy.tasks.frozenlake.env import RandomFrozenLakeEnv
from training.cli import main as train_main
from training.label_store import LabelStore
from tests.helpers.vlm_fixtures import make_client, server  # noqa: F401  (fixtures)

ROOT = Path(__file__).resolve().parents[2]
SECRET = "sk-never-print-me-123"
TINY = ["--env", "frozenlake-4x4", "--method", "bc", "--image-size", "16", "--eval-episodes", "3",
        "--sup-epochs", "2", "--precision", "fp32", "--quiet", "--threads", "1"]


def vlm(server, *extra):
    return ["--expert", "vlm", "--vlm-base-url", server.url, "--vlm-model", "oracle-echo", "--vlm-backoff", "0.01",
            "--vlm-api-key-env", "CERL_TEST_KEY", *extra]


def train(out, *args):
    return CliRunner().invoke(train_main, ["--out", str(out), *TINY, *args])


def answered_pairs(server):
    """(image key, query) of every request the server answered, i.e. every label paid for."""
    pairs = []
    for e in server.answered:
        query = max((q for q in RandomFrozenLakeEnv.ORACLE if f"'{q}'" in e.prompt), key=len)
        pairs.append((LabelStore.image_key(e.image), query))
    return pairs


def test_vlm_expert_trains_exactly_like_the_oracle(server, tmp_path, monkeypatch):
    monkeypatch.setenv("CERL_TEST_KEY", SECRET)
    a = train(tmp_path / "vlm", "--budget", "40", *vlm(server, "--vlm-price-input", "0.4", "--vlm-price-output", "1.6"))
    assert a.exit_code == 0, a.output
    b = train(tmp_path / "oracle", "--budget", "40")
    assert b.exit_code == 0, b.output
    assert len(server.answered) == 40 and len(set(answered_pairs(server))) == 40
    with np.load(tmp_path / "vlm" / "dsup.npz") as x, np.load(tmp_path / "oracle" / "dsup.npz") as y:
        assert all(np.array_equal(x[k], y[k]) for k in ("images", "query_ids", "labels"))  # the same D_sup
    ra, rb = (json.loads((tmp_path / n / "report.json").read_text()) for n in ("vlm", "oracle"))
    assert (ra["success_rate"], ra["decision_accuracy"]) == (rb["success_rate"], rb["decision_accuracy"])
    usage = ra["expert_usage"]
    assert usage["answers"] == 40 and usage["http_requests"] == 40 and ra["expert"] == "vlm:oracle-echo"
    assert usage["cost_usd"] > 0 and "expert cost          US$" in a.output
    assert json.loads((tmp_path / "vlm" / "expert_usage.json").read_text()) == usage
    final = [json.loads(l) for l in (tmp_path / "vlm" / "metrics.jsonl").read_text().splitlines()][-1]
    assert final["phase"] == "final" and final["expert/prompt_tokens"] == usage["prompt_tokens"]
    config = json.loads((tmp_path / "vlm" / "config.json").read_text())
    assert config["vlm"]["model"] == "oracle-echo" and config["vlm"]["api_key_env"] == "CERL_TEST_KEY"
    assert server.exchanges[0].headers["Authorization"] == f"Bearer {SECRET}"
    for path in (p for p in (tmp_path / "vlm").rglob("*") if p.is_file()):  # the key is in no file of the run
        assert SECRET.encode() not in path.read_bytes(), path  # (event files and metrics.csv included), nor in the output
    assert SECRET not in a.output


def test_bc_labels_several_expert_episodes_at_once_for_a_concurrent_vlm(server, tmp_path, monkeypatch):
    monkeypatch.setenv("CERL_TEST_KEY", SECRET)
    server.delay_s = 0.05  # long enough for the requests of one round to overlap
    run = train(tmp_path / "vlm", "--budget", "150", *vlm(server, "--vlm-concurrency", "4"))
    assert run.exit_code == 0, run.output
    assert server.max_in_flight == 4  # four episodes in lockstep, their pending queries in one batch
    pairs = answered_pairs(server)
    assert len(pairs) == 150 == len(set(pairs))  # the budget exactly, nothing paid twice
    with LabelStore.open(tmp_path / "vlm" / "labels.sqlite") as store:
        assert store.count() == 150
    assert (tmp_path / "vlm" / "dsup.npz").exists()  # successful episodes were kept


def test_a_server_that_stays_down_stops_the_run_and_resume_pays_nothing_twice(server, tmp_path):
    server.faults.extend([None] * 10)
    server.default_fault = "500"
    out = tmp_path / "run"
    failed = train(out, "--budget", "30", *vlm(server, "--vlm-max-attempts", "2"))
    assert failed.exit_code == 2
    lines = failed.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: the VLM server at http://127.0.0.1:")
    assert "2 attempts failed, the last with HTTP 500" in lines[0]
    assert "The 10 labels bought so far are kept in" in lines[0] and "--resume" in lines[0]
    with LabelStore.open(out / "labels.sqlite") as store:
        assert store.count() == 10
    rows = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["phase"] == "expert_failure" and rows[-1]["expert/failures"] == 1
    server.default_fault = None
    resumed = train(out, "--budget", "30", "--resume", *vlm(server, "--vlm-max-attempts", "2"))
    assert resumed.exit_code == 0, resumed.output
    pairs = answered_pairs(server)
    assert len(pairs) == 30 == len(set(pairs))  # every label paid for once
    usage = json.loads((out / "report.json").read_text())["expert_usage"]
    assert usage["answers"] == 30 and usage["failures"] == 1 and usage["http_requests"] == 10 + 2 + 20


def test_a_killed_run_resumes_without_paying_twice(server, tmp_path):
    out = tmp_path / "run"
    reached, resume = threading.Event(), threading.Event()

    def kill_point(exchange):
        if exchange.index == 12:  # the 13th label: hold it until the trainer is dead
            reached.set()
            resume.wait(60)
            server.faults.appendleft("drop")

    server.on_request = kill_point
    args = [sys.executable, "-m", "training.cli", "--out", str(out), *TINY, "--budget", "25", *vlm(server)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(args, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        assert reached.wait(120), proc.communicate(timeout=5)[0]
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        resume.set()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    with LabelStore.open(out / "labels.sqlite") as store:
        assert store.count() == 12  # each label committed before the next was asked
    server.on_request = None
    resumed = train(out, "--budget", "25", "--resume", *vlm(server))
    assert resumed.exit_code == 0, resumed.output
    pairs = answered_pairs(server)
    assert len(pairs) == 25 == len(set(pairs))
    with LabelStore.open(out / "labels.sqlite") as store:
        assert store.count() == 25
    usage = json.loads((out / "report.json").read_text())["expert_usage"]
    assert usage["answers"] == 25  # the killed run's spending was on disk before its labels were


def test_cerl_run_with_the_vlm_expert(server, tmp_path):
    tree = ROOT / "examples" / "trees" / "frozenlake.json"
    result = CliRunner().invoke(run_main, ["--tree", str(tree), "--env", "frozenlake-4x4", "--image-size", "32",
                                           "--episodes", "3", "--json", str(tmp_path / "run.json"),
                                           *vlm(server, "--vlm-price-input", "1")])
    assert result.exit_code == 0, result.output
    assert "expert vlm:oracle-echo at http://127.0.0.1:" in result.output and "VLM usage: " in result.output
    data = json.loads((tmp_path / "run.json").read_text())
    assert data["success_rate"] == 1.0 and data["decision_accuracy"] == 1.0  # graded against the oracle
    assert data["expert"] == "vlm:oracle-echo" and data["expert_usage"]["answers"] == len(server.answered) > 0
    assert data["expert_usage"]["cost_usd"] > 0 and "api_key" not in json.dumps(data["vlm"]).replace("api_key_env", "")

    server.default_fault = "503"
    down = CliRunner().invoke(run_main, ["--tree", str(tree), "--env", "frozenlake-4x4", "--image-size", "32",
                                         "--episodes", "1", *vlm(server, "--vlm-max-attempts", "2")])
    assert down.exit_code == 2 and down.output.count("\n") == 1 and "not answering" in down.output


def test_cerl_run_reports_the_episodes_finished_before_the_vlm_stopped(server, tmp_path):
    tree = ROOT / "examples" / "trees" / "frozenlake.json"
    args = ["--tree", str(tree), "--env", "frozenlake-4x4", "--image-size", "32", *vlm(server, "--vlm-max-attempts", "2")]
    assert CliRunner().invoke(run_main, [*args, "--episodes", "1"]).exit_code == 0
    first_episode = len(server.answered)  # the requests of episode 0
    server.answered.clear()
    server.faults.extend([None] * (first_episode + 1))  # episode 0 and one request of episode 1, then down
    server.default_fault = "503"
    result = CliRunner().invoke(run_main, [*args, "--episodes", "3", "--json", str(tmp_path / "run.json")])
    assert result.exit_code == 2
    lines = result.output.strip().splitlines()
    assert "| 1 of 3 episodes (seeds 1000000..1000000) |" in lines[0] and "success rate" in result.output
    assert lines[-1].startswith("Error: the VLM server") and "the report above covers the 1 episode finished before it" in lines[-1]
    data = json.loads((tmp_path / "run.json").read_text())
    assert data["episodes"] == 1 and data["episodes_requested"] == 3 and "not answering" in data["stopped"]
    assert data["expert_usage"]["answers"] == first_episode + 1  # everything paid for is in the report


def test_vlm_flags_are_checked(server, tmp_path):
    r = train(tmp_path / "a", "--expert", "vlm", "--vlm-model", "m")
    assert r.exit_code == 2 and "--expert vlm needs --vlm-base-url" in r.output
    r = train(tmp_path / "b", "--vlm-base-url", server.url)
    assert r.exit_code == 2 and "--vlm-base-url needs --expert vlm" in r.output
    r = train(tmp_path / "c", *vlm(server, "--expert-noise", "0.1"))
    assert r.exit_code == 2 and "apply to --expert oracle" in r.output
    r = train(tmp_path / "d", *vlm(server, "--vlm-prompt", str(tmp_path / "missing.txt")))
    assert r.exit_code == 2 and "cannot read the prompt template" in r.output and not (tmp_path / "d").exists()


def test_requests_in_flight_when_the_trainer_dies_are_counted(server, tmp_path):
    out = tmp_path / "run"
    held, release = threading.Event(), threading.Event()

    def hold_after_six(exchange):
        if exchange.index >= 6:  # the trainer has paid for these: hold them until it is dead
            held.set()
            release.wait(60)

    server.on_request = hold_after_six
    args = [sys.executable, "-m", "training.cli", "--out", str(out), *TINY, "--budget", "25", *vlm(server)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(args, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        assert held.wait(120), proc.communicate(timeout=5)[0]
        deadline = time.monotonic() + 2
        while server.in_flight < 4 and time.monotonic() < deadline:  # concurrency 4: let them all arrive
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        release.set()
        if proc.poll() is None:
            proc.kill()
    usage = json.loads((out / "expert_usage.json").read_text())
    assert usage["http_requests"] >= server.requests > 6  # every request the server got is on disk


def test_sigterm_stops_the_trainer_within_seconds_while_requests_hang(server, tmp_path):
    out = tmp_path / "run"
    held, release = threading.Event(), threading.Event()

    def hold_after_three(exchange):
        if exchange.index >= 3:  # the server stops answering (for a minute)
            held.set()
            release.wait(60)

    server.on_request = hold_after_three
    args = [sys.executable, "-m", "training.cli", "--out", str(out), *TINY, "--budget", "25", *vlm(server)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(args, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert held.wait(120), proc.communicate(timeout=5)
        time.sleep(0.3)
        proc.send_signal(signal.SIGTERM)
        t0 = time.monotonic()
        _, stderr = proc.communicate(timeout=30)
        elapsed = time.monotonic() - t0
    finally:
        release.set()
        if proc.poll() is None:
            proc.kill()
    assert elapsed < 5 and proc.returncode == 130, (elapsed, stderr)
    assert stderr.strip().splitlines()[-1].startswith("Error: SIGTERM: stopped") and SECRET not in stderr
    with LabelStore.open(out / "labels.sqlite") as store:
        assert store.count() == 3  # the three answers are kept
    usage = json.loads((out / "expert_usage.json").read_text())
    assert usage["answers"] == 3 and usage["http_requests"] >= server.requests


def test_a_damaged_usage_record_is_one_line_on_resume(server, tmp_path):
    out = tmp_path / "run"
    assert train(out, "--budget", "10", *vlm(server)).exit_code == 0
    for text in ('{"answers": "many"}', '{"http_requests": ' + "9" * 5000 + "}", '{"cost_usd": NaN}', "[1, 2]",
                 '{"answers": -3}'):
        (out / "expert_usage.json").write_text(text)
        result = train(out, "--budget", "10", "--resume", *vlm(server))
        assert result.exit_code == 2, result.output
        lines = result.output.strip().splitlines()
        assert len(lines) == 1 and "expert_usage.json" in lines[0], result.output


def test_a_server_turning_hostile_stops_cerl_train_in_one_line_and_keeps_the_labels(server, tmp_path):
    server.faults.extend([None] * 7)
    server.default_fault = lambda: ["deep", "bigint", "inf-usage", "huge"][server.requests % 4]
    out = tmp_path / "run"
    failed = train(out, "--budget", "30", *vlm(server, "--vlm-max-attempts", "2"))
    assert failed.exit_code == 2
    lines = failed.output.strip().splitlines()
    assert len(lines) == 1 and "not answering" in lines[0] and "The 7 labels bought so far are kept" in lines[0]
    with LabelStore.open(out / "labels.sqlite") as store:
        assert store.count() == 7
    usage = json.loads((out / "expert_usage.json").read_text())
    assert usage["answers"] == 7 and usage["failures"] >= 1 and usage["http_requests"] == server.requests
