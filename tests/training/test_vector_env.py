"""cerl-train --vector-env async (issue 20, parallel envs): the training envs step in worker
processes and the run's metrics are exactly those of the in-process (sync) run."""

import json

from click.testing import CliRunner

from training.cli import main

TINY = ["--env", "frozenlake-4x4", "--method", "rl_f", "--image-size", "16", "--num-envs", "2", "--rollout-steps", "48",
        "--eval-episodes", "3", "--eval-interval", "2", "--iterations", "2", "--precision", "fp32", "--quiet",
        "--no-tensorboard"]
TIMING = {"wall_time_s", "sps", "eval/inference_s_per_episode"}  # and the time/* phase seconds


def metrics_without_timing(out):
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in row.items() if k not in TIMING and not k.startswith("time/")} for row in rows]


def test_async_workers_give_the_same_metrics_as_sync(tmp_path):
    runs = {}
    for mode in ("sync", "async"):
        result = CliRunner().invoke(main, ["--out", str(tmp_path / mode), *TINY, "--vector-env", mode])
        assert result.exit_code == 0, result.output
        runs[mode] = metrics_without_timing(tmp_path / mode)
    rl = [r for r in runs["sync"] if r["phase"] == "rl"]
    assert [r["iteration"] for r in rl] == [1, 2]
    assert sum(r["rollout/episodes"] for r in rl) > 2  # episodes ended mid-rollout: the autoreset was exercised
    assert runs["async"] == runs["sync"]


def test_a_bad_vector_env_is_one_line_and_exit_2(tmp_path):
    result = CliRunner().invoke(main, ["--out", str(tmp_path / "run"), *TINY, "--vector-env", "threads"])
    assert result.exit_code == 2
    assert "'threads' is not one of 'sync', 'async'" in result.output
    assert "Traceback" not in result.output and not (tmp_path / "run").exists()


def test_fewer_workers_than_envs_give_the_same_metrics_as_sync(tmp_path):
    three = [a if a != "2" or TINY[i - 1] != "--num-envs" else "3" for i, a in enumerate(TINY)]  # 3 envs
    runs = {}
    for name, extra in (("sync", []), ("workers", ["--env-workers", "2"])):  # groups of 2 and 1 envs
        result = CliRunner().invoke(main, ["--out", str(tmp_path / name), *three, *extra])
        assert result.exit_code == 0, result.output
        runs[name] = metrics_without_timing(tmp_path / name)
    assert json.loads((tmp_path / "workers" / "config.json").read_text())["vector_env"] == "async"
    assert sum(r["rollout/episodes"] for r in runs["sync"] if r["phase"] == "rl") > 3
    assert runs["workers"] == runs["sync"]


def test_more_workers_than_envs_is_one_line_and_exit_2(tmp_path):
    result = CliRunner().invoke(main, ["--out", str(tmp_path / "run"), *TINY, "--env-workers", "3"])
    assert result.exit_code == 2, result.output
    assert "--env-workers is from 1 to the number of envs (2), got 3" in result.output
    assert "Traceback" not in result.output and not (tmp_path / "run").exists()
