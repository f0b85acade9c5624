import json

import pytest

from cerl_deploy.errors import CerlError
from training.run_files import MetricsLog, read_json, read_metrics


def test_a_row_cut_short_by_a_kill_is_dropped_when_the_log_reopens(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"phase": "rl", "iteration": 1}\n{"phase": "rl", "itera')
    log = MetricsLog(path, start=0.0)
    log.write(phase="rl", iteration=2)
    log.close()
    assert [r["iteration"] for r in read_metrics(path)] == [1, 2]


def test_drop_removes_only_the_rows_named_and_the_log_goes_on(tmp_path):
    path = tmp_path / "metrics.jsonl"
    log = MetricsLog(path, start=0.0)
    for i in range(4):
        log.write(phase="rl", iteration=i)
    log.write(phase="final")
    log.drop(lambda row: row.get("phase") == "rl" and row["iteration"] > 1)
    log.write(phase="rl", iteration=2)
    log.close()
    assert [(r["phase"], r.get("iteration")) for r in read_metrics(path)] == [("rl", 0), ("rl", 1), ("final", None), ("rl", 2)]


def test_unreadable_files_are_one_line_errors_that_name_them(tmp_path):
    metrics = tmp_path / "metrics.jsonl"
    metrics.write_text('{"a": 1}\n{"b": \n')
    with pytest.raises(CerlError, match=r"metrics.jsonl:2: not a JSON row"):
        read_metrics(metrics)
    config = tmp_path / "config.json"
    config.write_text('{"task": "numberline",')
    with pytest.raises(CerlError, match=r"config.json: not valid JSON"):
        read_json(config)
    config.write_text(json.dumps({"task": "numberline"}))
    assert read_json(config) == {"task": "numberline"}
