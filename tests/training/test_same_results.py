"""Same seeds, same results: a FrozenLake 4x4 BC run and a short CERL run give the metrics that
bda000a gave (``same_results_bda000a.json``), before the episode loop, the greedy rule and the
training settings were each written once.

The BC run matches exactly. The CERL run's PPO rows match to 1e-5 relative (1e-6 absolute): since the update and
the rollout encode each distinct frame once (``training.ppo.distinct_rows``,
``training.rollout.ForwardCache``), the same loss is summed in another float order; its
evaluations and final model's episodes still match exactly. Table 3's convolutions on distinct
windows (``training.receptive_fields``) sum in yet another order, so these runs turn them off
(``CERL_DISTINCT_WINDOWS=0``); tests/training/test_receptive_fields.py checks that they give the
plain encoder's logits and gradients.

The expected numbers were produced on an AMD EPYC in fp32 with one torch thread (the commands
below); another CPU's float kernels may train another model, so a failure there is worth
rerunning on the machine class that produced them before suspecting the code.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
EXPECTED = json.loads((Path(__file__).with_name("same_results_bda000a.json")).read_text())
TIMING = {"wall_time_s", "sps", "eval/inference_s_per_episode"}  # and the time/* phase seconds (added later)
COMMON = ["--env", "frozenlake-4x4", "--seed", "0", "--image-size", "64", "--threads", "1", "--precision", "fp32",
          "--quiet", "--no-tensorboard", "--eval-episodes", "8", "--budget", "300", "--sup-epochs", "30"]
RUNS = {
    "bc": ["--method", "bc"],
    "cerl": ["--method", "cerl", "--iterations", "2", "--rollout-steps", "64", "--num-envs", "4", "--eval-interval", "1"],
}


def row_name(row: dict) -> str:
    return f"{row['phase']} row, iteration {row.get('iteration', '-')}, epoch {row.get('epoch', '-')}"


@pytest.mark.slow
@pytest.mark.parametrize("run", list(RUNS))
def test_a_run_gives_the_metrics_of_bda000a(tmp_path, run):
    out = tmp_path / run
    env = {**os.environ, "PYTHONPATH": str(ROOT), "CERL_DISTINCT_WINDOWS": "0"}  # bda000a's whole-image float order
    proc = subprocess.run([sys.executable, "-m", "training.cli", *COMMON, *RUNS[run], "--out", str(out)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    got = [{k: v for k, v in row.items() if k not in TIMING and not k.startswith("time/")} for row in rows]
    expected = EXPECTED[run]["metrics"]
    assert [row["phase"] for row in got] == [row["phase"] for row in expected]
    for mine, theirs in zip(got, expected):
        assert mine.keys() == theirs.keys()
        for key, value in theirs.items():
            exact = run == "bc" or not isinstance(value, float) or key.startswith("eval/")
            assert mine[key] == (value if exact else pytest.approx(value, rel=1e-5, abs=1e-6)), (row_name(mine), key)

    # the final model, played again by the one episode loop: one env or a pool, the same episodes
    import torch

    from training.checkpoint import Checkpoint
    from training.evaluate import EvalResult, play

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        ck = Checkpoint.load(out / "model.pt")
        for pool in (1, 4):
            report = play(ck.model, ck.tree, ck.task, ck.model.config.image_size, 8, pool=pool)
            result = {k: v for k, v in vars(EvalResult.of(report)).items() if k not in ("inference_s_per_episode",)}
            assert result == EXPECTED[run]["final_eval"]
            assert {str(k): v for k, v in report.node_calls.items()} == EXPECTED[run]["node_calls"]
            assert {str(k): v for k, v in report.node_agreed.items()} == EXPECTED[run]["node_agreed"]
    finally:
        torch.set_num_threads(threads)
