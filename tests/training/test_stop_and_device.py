"""cerl-train's early stop (--stop-at-success, --stop-patience) and --device, end to end on NumberLine."""

import json

import pytest
import torch
from click.testing import CliRunner

from cerl_deploy.errors import CerlError
from training.checkpoint import Checkpoint
from training.cli import main
from training.config import PROFILES, TrainArgs
from training.device import resolve_device
from training.run_files import read_metrics

TINY = ["--env", "numberline", "--image-size", "16", "--num-envs", "2", "--rollout-steps", "16", "--eval-episodes", "3",
        "--eval-interval", "1", "--precision", "fp32", "--quiet", "--no-tensorboard"]
TIMINGS = ("wall_time_s", "sps", "eval/inference_s_per_episode")
needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
without_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error without a CUDA GPU")


def train(out, *extra):
    return CliRunner().invoke(main, ["--out", str(out), *TINY, *extra])


def rows_without_timings(out):
    return [{k: v for k, v in row.items() if k not in TIMINGS and not k.startswith("time/")}
            for row in read_metrics(out / "metrics.jsonl")]


def test_the_stopping_rules_are_off_in_both_profiles():
    for profile in PROFILES.values():
        assert profile.stop_at_success is None and profile.stop_patience is None
    cfg = TrainArgs(task="numberline", profile="paper").resolved()
    assert cfg.stop_at_success is None and cfg.stop_patience is None and cfg.stop_evals == 1


def test_a_threshold_stops_the_run_and_says_why_where_and_resume_does_not_go_on(tmp_path):
    out = tmp_path / "run"
    # a 0% threshold is reached by every evaluation: the second in a row (iteration 2 of 6) stops it
    result = train(out, "--method", "rl_f", "--iterations", "6", "--stop-at-success", "0", "--stop-evals", "2")
    assert result.exit_code == 0, result.output
    assert "stopped early        at iteration 2 (32 env steps): success_threshold" in result.output
    report = json.loads((out / "report.json").read_text())
    assert report["stopped_early"] is True and report["stop_reason"] == "success_threshold"
    assert (report["stop_iteration"], report["stop_env_steps"]) == (2, 32)
    rl = [r for r in read_metrics(out / "metrics.jsonl") if r["phase"] == "rl"]
    assert [r["iteration"] for r in rl] == [1, 2]
    assert rl[-1]["stop/reason"] == "success_threshold" and rl[-1]["stop/early"] == 1 and "stop/reason" not in rl[0]
    # the model kept is the last one: the one of the stopping evaluation
    assert Checkpoint.load(out / "model.pt").metrics["success_rate"] == rl[-1]["eval/success_rate"]
    before = rows_without_timings(out)
    again = train(out, "--method", "rl_f", "--iterations", "6", "--stop-at-success", "0", "--stop-evals", "2", "--resume")
    assert again.exit_code == 0, again.output
    after = rows_without_timings(out)
    assert [r for r in after if r["phase"] == "rl"] == [r for r in before if r["phase"] == "rl"]  # no iteration 3
    assert json.loads((out / "report.json").read_text())["stop_iteration"] == 2


def test_patience_stops_a_run_without_progress(tmp_path):
    out = tmp_path / "run"
    result = train(out, "--method", "rl_f", "--iterations", "8", "--stop-patience", "1")
    assert result.exit_code == 0, result.output
    report = json.loads((out / "report.json").read_text())
    rl = [r for r in read_metrics(out / "metrics.jsonl") if r["phase"] == "rl"]
    successes = [r["eval/success_rate"] for r in rl]
    # patience 1 stops at the first evaluation that does not beat every earlier success rate
    expected = next((i for i in range(1, len(successes)) if successes[i] <= max(successes[:i])), None)
    if expected is None or expected + 1 == 8:
        assert report["stopped_early"] is False
    else:
        assert report["stop_reason"] == "no_improvement" and report["stop_iteration"] == expected + 1 == len(rl)


def test_stop_settings_that_do_not_apply_are_one_line_errors(tmp_path):
    for extra, needle in ((["--method", "bc", "--stop-at-success", "90"], "apply to RL methods"),
                          (["--method", "rl_f", "--stop-evals", "3"], "--stop-evals needs --stop-at-success")):
        result = train(tmp_path / "x", *extra)
        assert result.exit_code == 2 and needle in result.output, result.output
    assert not (tmp_path / "x").exists()


def test_device_cpu_gives_bit_identical_metrics_to_the_default(tmp_path):
    for name, extra in (("default", []), ("cpu", ["--device", "cpu"])):
        result = train(tmp_path / name, "--method", "cerl", "--budget", "20", "--sup-epochs", "2", "--iterations", "2",
                       "--seed", "3", *extra)
        assert result.exit_code == 0, result.output
    assert rows_without_timings(tmp_path / "default") == rows_without_timings(tmp_path / "cpu")
    a, b = (Checkpoint.load(tmp_path / n / "model.pt").model.state_dict() for n in ("default", "cpu"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_resolve_device_names():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    for bad in ("gpu", "cuda:x", "CUDA", ""):
        with pytest.raises(CerlError, match="auto, cpu, cuda or cuda:N"):
            resolve_device(bad)


@without_cuda
def test_device_cuda_without_cuda_is_a_one_line_error_before_anything_is_written(tmp_path):
    result = train(tmp_path / "run", "--method", "rl_f", "--iterations", "1", "--device", "cuda")
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and "--device cuda: CUDA is not available" in lines[0] and "--device cpu" in lines[0]
    assert not (tmp_path / "run").exists()


@needs_cuda
def test_training_on_cuda_writes_a_checkpoint_that_loads_on_the_cpu(tmp_path):
    result = train(tmp_path / "run", "--method", "cerl", "--budget", "20", "--sup-epochs", "2", "--iterations", "2",
                   "--device", "cuda", "--precision", "auto")
    assert result.exit_code == 0, result.output
    ck = Checkpoint.load(tmp_path / "run" / "model.pt")
    assert all(t.device.type == "cpu" for t in ck.model.state_dict().values())
    assert 0 <= ck.metrics["success_rate"] <= 1


@needs_cuda
def test_cuda_index_past_the_devices_is_a_one_line_error():
    with pytest.raises(CerlError, match="CUDA device"):
        resolve_device(f"cuda:{torch.cuda.device_count()}")
