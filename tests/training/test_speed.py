"""The speed work of issue 20 changes no result: the time/ metrics and --time-breakdown, and a run
with FrozenLake's cached frames is bit-identical to one that renders every frame afresh."""

import json

import torch
from click.testing import CliRunner

from cerl_deploy.tasks.base import CerlEnv
from cerl_deploy.tasks.frozenlake.env import RandomFrozenLakeEnv
from training.checkpoint import Checkpoint
from training.cli import main
from training.timing import OPTIONAL_PHASES, PHASES, PhaseTimer, breakdown_table

TINY = ["--task", "frozenlake-4x4", "--method", "rl_f", "--image-size", "16", "--num-envs", "2", "--rollout-steps", "32",
        "--eval-episodes", "3", "--eval-interval", "2", "--iterations", "2", "--precision", "fp32", "--quiet",
        "--no-tensorboard"]


def rl_rows(out):
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    return [r for r in rows if r["phase"] == "rl"]


def test_every_iteration_has_its_phase_times_and_the_breakdown_is_printed(tmp_path):
    result = CliRunner().invoke(main, ["--out", str(tmp_path / "run"), *TINY, "--time-breakdown"])
    assert result.exit_code == 0, result.output
    rows = rl_rows(tmp_path / "run")
    assert [r["iteration"] for r in rows] == [1, 2]
    for row in rows:
        assert set(PHASES) - set(OPTIONAL_PHASES) <= set(row)
        parts = row["time/rollout_model_s"] + row["time/rollout_tree_s"] + row["time/rollout_env_s"]
        assert 0 < parts <= row["time/rollout_s"] + 1e-3
        assert row["time/rollout_s"] + row["time/update_s"] + row.get("time/eval_s", 0) <= row["time/iteration_s"] + 1e-3
        assert 0 <= row["time/er_s"] <= row["time/update_s"]  # no ER here: only the check that skips it
    assert ["time/eval_s" in r for r in rows] == [False, True]  # the evaluation iteration only
    assert "time per PPO iteration (mean of 2; evaluation on 1)" in result.output
    for name in ("rollout", "rollout_env", "update", "eval", "iteration"):
        assert f" {name} " in result.output
    assert "loop_labels" not in result.output  # no --loop-labels: no line for its rounds


def test_breakdown_table_means_and_shares():
    rows = [{"phase": "rl", "time/rollout_s": 1.0, "time/update_s": 3.0, "time/iteration_s": 4.0},
            {"phase": "rl", "time/rollout_s": 3.0, "time/update_s": 1.0, "time/eval_s": 4.0, "time/iteration_s": 8.0},
            {"phase": "final", "time/iteration_s": 100.0}]
    lines = {line.split()[0]: line.split()[1:] for line in breakdown_table(rows).splitlines()[2:]}
    assert lines["rollout"] == ["2.000", "33.3%"] and lines["eval"] == ["2.000", "33.3%"]
    assert lines["iteration"] == ["6.000", "100.0%"]
    assert breakdown_table([]).startswith("time breakdown: no timed")


def test_phase_timer_sums_and_restarts():
    timer = PhaseTimer()
    for _ in range(3):
        with timer.phase("time/er_s"):
            pass
    taken = timer.take()
    assert set(taken) == {"time/er_s"} and taken["time/er_s"] >= 0
    assert timer.take() == {} and set(taken) <= set(PHASES)


def test_cached_frames_train_bit_identically_to_fresh_renders(tmp_path, monkeypatch):
    assert CliRunner().invoke(main, ["--out", str(tmp_path / "cached"), *TINY]).exit_code == 0
    monkeypatch.setattr(RandomFrozenLakeEnv, "_observe", CerlEnv._observe)  # every frame drawn by gymnasium
    assert CliRunner().invoke(main, ["--out", str(tmp_path / "fresh"), *TINY]).exit_code == 0
    cached, fresh = (Checkpoint.load(tmp_path / n / "model.pt").model.state_dict() for n in ("cached", "fresh"))
    for key, value in cached.items():
        assert torch.equal(value, fresh[key]), key
    timing = ("wall_time_s", "sps", "eval/inference_s_per_episode")
    strip = lambda out: [{k: v for k, v in r.items() if k not in timing and not k.startswith("time/")}  # noqa: E731
                         for r in rl_rows(out)]
    assert strip(tmp_path / "cached") == strip(tmp_path / "fresh")
