"""metrics.csv and the TensorBoard event files: the rows and names of metrics.jsonl, read back."""

import csv
import json

import pytest
from click.testing import CliRunner

from training.cli import main
from training.run_files import MetricsLog, read_metrics

TINY = ["--image-size", "16", "--num-envs", "2", "--rollout-steps", "16", "--eval-episodes", "3", "--eval-interval", "1",
        "--sup-epochs", "3", "--precision", "fp32", "--quiet"]


def csv_rows(path):
    with path.open(newline="") as fh:
        return list(csv.reader(fh))


def as_cells(row, header):
    cell = lambda v: json.dumps(v) if isinstance(v, list) else str(int(v) if isinstance(v, bool) else v)  # noqa: E731
    return [cell(row[c]) if c in row else "" for c in header]


def test_csv_has_every_row_and_a_header_of_every_name_and_follows_drops(tmp_path):
    log = MetricsLog(tmp_path / "metrics.jsonl", start=0.0)
    log.write(phase="bc", labels_spent=10, stopped_idle=False)
    log.write(phase="bc", epoch=1, **{"sup/val_loss": 0.5, "sup/val_accuracy": 0.75})  # new names: header widens
    log.write(phase="bc", bc_split=[8, 1, 1])
    for i in (1, 2, 3):
        log.write(phase="rl", iteration=i, env_steps=16 * i, **{"loss/policy": 0.1 * i})
    log.drop(lambda row: row.get("phase") == "rl" and row["iteration"] > 1)  # what a resume does
    log.write(phase="rl", iteration=2, env_steps=32, **{"loss/policy": 0.25})
    log.close()
    rows = read_metrics(tmp_path / "metrics.jsonl")
    table = csv_rows(tmp_path / "metrics.csv")
    header = table[0]
    assert header == ["wall_time_s", "phase", "labels_spent", "stopped_idle", "epoch", "sup/val_loss",
                      "sup/val_accuracy", "bc_split", "iteration", "env_steps", "loss/policy"]
    assert table[1:] == [as_cells(row, header) for row in rows]
    assert [r[header.index("iteration")] for r in table[1:]] == ["", "", "", "1", "2"]
    assert table[3][header.index("bc_split")] == "[8, 1, 1]" and table[1][header.index("stopped_idle")] == "0"


def test_reopening_rebuilds_the_csv_from_the_record(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"phase": "rl", "iteration": 1}\n{"phase": "rl", "iter')  # a kill cut the last row
    (tmp_path / "metrics.csv").write_text("stale\n")
    MetricsLog(path, start=0.0).close()
    assert csv_rows(tmp_path / "metrics.csv") == [["phase", "iteration"], ["rl", "1"]]


def scalars(folder):
    """{tag: [(step, value)]} of the event files in ``folder``."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(folder))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def numeric(row):
    return {k: v for k, v in row.items() if k not in ("phase", "wall_time_s") and isinstance(v, (int, float))}


def test_a_run_folder_opens_in_tensorboard_with_the_metrics_names_and_steps(tmp_path):
    pytest.importorskip("tensorboard")
    out = tmp_path / "run"
    result = CliRunner().invoke(main, ["--out", str(out), *TINY, "--env", "numberline", "--method", "cerl",
                                       "--budget", "30", "--iterations", "2"])
    assert result.exit_code == 0, result.output
    assert "metrics.csv, tensorboard/" in result.output
    rows = read_metrics(out / "metrics.jsonl")
    assert sorted(p.name for p in (out / "tensorboard").iterdir()) == ["bc", "final", "rl"]
    for phase in ("bc", "rl", "final"):
        expected: dict[str, list] = {}
        for row in (r for r in rows if r["phase"] == phase):
            if phase == "rl":
                step = row["env_steps"]
            elif phase == "bc":
                step = row.get("epoch", row.get("bc_epochs_run", 0))
            else:
                step = max(r["env_steps"] for r in rows if r["phase"] == "rl")
            for name, value in numeric(row).items():
                expected.setdefault(name, []).append((step, pytest.approx(float(value), rel=1e-6)))
        assert scalars(out / "tensorboard" / phase) == expected, phase
    rl = scalars(out / "tensorboard" / "rl")
    assert [s for s, _ in rl["eval/success_rate"]] == [0, 16, 32]  # global_step = env steps
    bc = scalars(out / "tensorboard" / "bc")
    assert [s for s, _ in bc["sup/val_accuracy"]] == [1, 2, 3]  # global_step = epochs
    assert csv_rows(out / "metrics.csv")[0][:2] == ["wall_time_s", "phase"]
    assert len(csv_rows(out / "metrics.csv")) == 1 + len(rows)


def test_a_resumed_phase_leaves_each_step_once_in_the_event_files(tmp_path):
    pytest.importorskip("tensorboard")
    path = tmp_path / "metrics.jsonl"
    log = MetricsLog(path, start=0.0, tensorboard=True)
    for i in (1, 2, 3):
        log.write(phase="rl", iteration=i, env_steps=16 * i, **{"loss/policy": float(i)})
    log.close()
    log = MetricsLog(path, start=0.0, tensorboard=True)  # resumed from the checkpoint at iteration 1
    log.drop(lambda row: row.get("phase") == "rl" and row["iteration"] > 1)
    log.write(phase="rl", iteration=2, env_steps=32, **{"loss/policy": 20.0})
    log.write(phase="final", **{"eval/success_rate": 0.5})
    log.close()
    events = scalars(tmp_path / "tensorboard" / "rl")
    assert events["loss/policy"] == [(16, 1.0), (32, 20.0)]
    assert scalars(tmp_path / "tensorboard" / "final") == {"eval/success_rate": [(32, 0.5)]}


def test_no_tensorboard_writes_no_event_files(tmp_path):
    out = tmp_path / "run"
    result = CliRunner().invoke(main, ["--out", str(out), *TINY, "--env", "numberline", "--method", "bc",
                                       "--budget", "10", "--no-tensorboard"])
    assert result.exit_code == 0, result.output
    assert not (out / "tensorboard").exists() and (out / "metrics.csv").exists()
    assert json.loads((out / "config.json").read_text())["tensorboard"] is False
