"""Paid labels and resume: an emptied or missing label store is refused on --resume, damaged
dsup.npz / checkpoint fields / RL state are one line each, and SIGTERM / SIGINT stop cerl-train
(resumable) and cerl-run (with the report of the finished episodes) within seconds."""

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from training.checkpoint import Checkpoint, CheckpointError
from training.cli import main

ROOT = Path(__file__).resolve().parents[2]
TINY = ["--env", "numberline", "--image-size", "16", "--num-envs", "2", "--rollout-steps", "16",
        "--eval-episodes", "2", "--eval-interval", "1", "--sup-epochs", "2", "--precision", "fp32", "--quiet",
        "--threads", "1"]
BC = [*TINY, "--method", "bc", "--budget", "20"]
CERL = [*TINY, "--method", "cerl", "--budget", "20", "--iterations", "2"]


def train(out, *args):
    return CliRunner().invoke(main, ["--out", str(out), *args])


def one_line_exit_2(result, *needles):
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), result.output
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def finished_cerl_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "cerl"
    result = train(out, *CERL)
    assert result.exit_code == 0, result.output
    return out


def copy_of(run: Path, tmp_path: Path) -> Path:
    import shutil

    out = tmp_path / "run"
    shutil.copytree(run, out)
    return out


def test_a_missing_label_store_is_refused_on_resume(finished_cerl_run, tmp_path):
    out = copy_of(finished_cerl_run, tmp_path)
    for name in ("labels.sqlite", "labels.sqlite-wal", "labels.sqlite-shm"):
        (out / name).unlink(missing_ok=True)
    line = one_line_exit_2(train(out, *CERL, "--resume"), "labels.sqlite: missing", "bought 20 labels",
                           "another --out")
    assert "--resume would buy them all again" in line and not (out / "labels.sqlite").exists()


def test_an_emptied_label_store_is_refused_on_resume(finished_cerl_run, tmp_path):
    out = copy_of(finished_cerl_run, tmp_path)
    with sqlite3.connect(out / "labels.sqlite") as db:
        db.execute("DELETE FROM labels")
    one_line_exit_2(train(out, *CERL, "--resume"), "labels.sqlite: empty")


def test_a_fresh_run_killed_before_any_label_may_resume(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    result = train(out, *BC, "--resume")  # nothing bought yet: nothing to protect
    assert result.exit_code == 0, result.output


@pytest.mark.parametrize("damage, needle", [
    (lambda p: p.write_bytes(b"PK\x03\x04 not really a zip"), "not a readable D_sup file"),
    (lambda p: p.write_bytes(b""), "not a readable D_sup file"),
    (lambda p: np.savez(p, images=np.zeros((2, 16, 16, 3), np.uint8)), "no array 'query_ids'"),
    (lambda p: np.savez(p, images=np.zeros((2, 16, 16, 3), np.uint8), query_ids=np.zeros(3, np.int64),
                        labels=np.zeros(2, bool)), "do not match"),
    (lambda p: np.savez(p, images=np.zeros((2, 16, 16, 3), np.float32), query_ids=np.zeros(2, np.int64),
                        labels=np.zeros(2, bool)), "expected uint8"),
    (lambda p: np.savez(p, images=np.zeros((1, 16, 16, 3), np.uint8), query_ids=np.array([99]),
                        labels=np.zeros(1, bool)), "outside the tree's"),
    (lambda p: np.savez(p, images=np.array([{"a": 1}], dtype=object), query_ids=np.zeros(1, np.int64),
                        labels=np.zeros(1, bool)), "not a readable D_sup file"),  # pickled: refused
])
def test_a_damaged_dsup_is_one_line(finished_cerl_run, tmp_path, damage, needle):
    out = copy_of(finished_cerl_run, tmp_path)
    path = out / "dsup.npz"
    damage(path)
    one_line_exit_2(train(out, *CERL, "--resume"), "dsup.npz: ", needle, "delete it")


@pytest.mark.parametrize("field, value", [("metrics", [1, 2]), ("extra", 7), ("metrics", "x"), ("task", 3)])
def test_checkpoint_fields_of_the_wrong_type_are_one_line(finished_cerl_run, tmp_path, field, value):
    payload = torch.load(finished_cerl_run / "model.pt", weights_only=True)
    payload[field] = value
    torch.save(payload, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match=f"'{field}' must be a") as exc:
        Checkpoint.load(tmp_path / "bad.pt")
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("change", [
    lambda extra: extra.pop("optimizer"),
    lambda extra: extra.__setitem__("iteration", "many"),
    lambda extra: extra.__setitem__("iteration", 10**6),
    lambda extra: extra.__setitem__("optimizer", {"state": 1}),
])
def test_a_damaged_rl_state_is_one_line(finished_cerl_run, tmp_path, change):
    out = copy_of(finished_cerl_run, tmp_path)
    payload = torch.load(out / "state.pt", weights_only=True)
    change(payload["extra"])
    torch.save(payload, out / "state.pt")
    one_line_exit_2(train(out, *CERL, "--resume"), "state.pt: not a resumable RL state", "delete it")


def _wait_for(predicate, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.05)
    return False


def _default_sigint() -> None:
    """In the child: a shell's background job (`pytest ... &`) starts with SIGINT ignored, and
    Python then installs no KeyboardInterrupt handler; restore the default whatever ran pytest."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_cerl_train_stops_on_a_signal_within_seconds_and_resumes(tmp_path, sig):
    out = tmp_path / "run"
    args = [*TINY, "--method", "rl_f", "--iterations", "12"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "training.cli", "--out", str(out), *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=_default_sigint)
    try:
        assert _wait_for(lambda: (out / "state.pt").exists(), 120), proc.communicate(timeout=5)
        proc.send_signal(sig)
        t0 = time.monotonic()
        stdout, stderr = proc.communicate(timeout=30)
        elapsed = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    # The stop itself is proven below (exit 130, fewer than 12 iterations done); the bound only
    # catches a hang: a few seconds on an idle machine, 14.5 s measured with the cores saturated.
    assert elapsed < 25, elapsed
    # 130, or death by SIGINT, which a shell reports as 130 too. Seen once in about 30 runs, with
    # the one-line message below printed; the likely cause: CPython ends itself with SIGINT at exit
    # when a KeyboardInterrupt left a C extension's PyRun_* call, even one the CLI caught later
    # (the interpreter's "unhandled KeyboardInterrupt" flag stays set; bpo-1054041, gh-128130).
    assert proc.returncode in (130, -signal.SIGINT), (stdout, stderr)
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"Error: {sig.name}: stopped") and "--resume" in lines[0], stderr
    rows = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
    done = max(r["iteration"] for r in rows if r.get("phase") == "rl")
    assert 0 < done < 12
    state = Checkpoint.load(out / "state.pt")
    assert 0 < state.extra["iteration"] <= done  # resume continues from the last saved iteration
    if sig == signal.SIGTERM:
        resumed = train(out, *args, "--resume")
        assert resumed.exit_code == 0, resumed.output
        rows = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
        assert [r["iteration"] for r in rows if r.get("phase") == "rl"] == list(range(1, 13))


def test_cerl_run_on_sigint_reports_the_finished_episodes(tmp_path):
    tree = ROOT / "examples" / "trees" / "numberline.json"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "cerl_deploy.cli.run", "--tree", str(tree), "--env", "numberline",
                             "--image-size", "16", "--episodes", "1000000", "--json", str(tmp_path / "r.json")],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_default_sigint)
    try:
        time.sleep(4)  # imports, then episodes of a few milliseconds each
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, (stdout, stderr)
    assert " of 1000000 episodes" in stdout and "success rate" in stdout, stdout
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "interrupted by SIGINT" in lines[0] and "the report above covers the" in lines[0]
    data = json.loads((tmp_path / "r.json").read_text())
    assert 0 < data["episodes"] < 1000000 and data["stopped"].startswith("interrupted by SIGINT")


@pytest.mark.parametrize("field, value", [("image_size", 16384), ("vocab_size", 10**9), ("hidden_dim", 10**7),
                                          ("image_size", "128"), ("text_dim", -1)])
def test_a_checkpoint_asking_for_a_huge_network_is_refused_before_allocating(finished_cerl_run, tmp_path,
                                                                             field, value):
    payload = torch.load(finished_cerl_run / "model.pt", weights_only=True)
    payload["config"][field] = value
    torch.save(payload, tmp_path / "huge.pt")
    t0 = time.monotonic()
    with pytest.raises(CheckpointError, match=f"{field} must be an integer from") as exc:
        Checkpoint.load(tmp_path / "huge.pt")
    assert time.monotonic() - t0 < 5 and "\n" not in str(exc.value)
