import json

import pytest
import torch
from click.testing import CliRunner

from cerl_deploy.stats import format_percent_interval, wilson_interval
from training.checkpoint import Checkpoint
from training.cli import main

TINY = ["--image-size", "16", "--num-envs", "2", "--rollout-steps", "16", "--eval-episodes", "3", "--eval-interval", "1",
        "--sup-epochs", "2", "--precision", "fp32", "--quiet"]


def train(out, *extra):
    return CliRunner().invoke(main, ["--out", str(out), *TINY, *extra])


def test_small_cerl_run_through_the_cli(tmp_path):
    result = train(tmp_path / "run", "--env", "numberline", "--method", "cerl", "--budget", "40", "--iterations", "2")
    assert result.exit_code == 0, result.output
    assert "cerl on numberline" in result.output and "decision accuracy" in result.output
    for name in ("model.pt", "metrics.jsonl", "report.json", "learning_curve.png", "config.json", "labels.sqlite",
                 "init.pt", "dsup.npz", "state.pt"):
        assert (tmp_path / "run" / name).exists(), name
    rows = [json.loads(l) for l in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    rl = [r for r in rows if r.get("phase") == "rl"]
    assert [r["iteration"] for r in rl] == [0, 1, 2]  # 0: the BC policy before PPO
    assert all("eval/success_rate" in r for r in rl) and all("sps" in r for r in rl[1:])
    ckpt = Checkpoint.load(tmp_path / "run" / "model.pt")
    assert ckpt.method == "cerl" and ckpt.task == "numberline" and 0 <= ckpt.metrics["success_rate"] <= 1
    assert torch.load(tmp_path / "run" / "model.pt", weights_only=True)["format"] == "cerl-checkpoint"
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    interval = wilson_interval(round(3 * report["success_rate"]), 3)
    assert report["success_ci95"] == pytest.approx(list(interval))
    assert f"95% CI {format_percent_interval(*interval)}, Wilson" in result.output


def test_a_critic_warmup_as_long_as_the_rl_phase_leaves_the_classifier_as_bc_left_it(tmp_path):
    result = train(tmp_path / "run", "--env", "numberline", "--method", "cerl", "--budget", "40", "--iterations", "2",
                   "--critic-warmup", "2")
    assert result.exit_code == 0, result.output
    init = Checkpoint.load(tmp_path / "run" / "init.pt").model.state_dict()
    final = Checkpoint.load(tmp_path / "run" / "model.pt").model.state_dict()
    assert [k for k in init if not torch.equal(init[k], final[k])] == [k for k in init if k.startswith("critic.")]
    assert json.loads((tmp_path / "run" / "config.json").read_text())["critic_warmup"] == 2
    _one_line_exit_2(train(tmp_path / "bc", "--env", "numberline", "--method", "bc", "--critic-warmup", "1"),
                     "--critic-warmup applies to RL methods, not bc")


def test_the_revisit_penalty_changes_the_update_and_not_the_first_rollouts_task_statistics(tmp_path):
    runs = {}
    for name, extra in (("plain", ()), ("penalty", ("--revisit-penalty", "0.5"))):
        result = train(tmp_path / name, "--env", "numberline", "--method", "cerl", "--budget", "40",
                       "--iterations", "1", "--seed", "3", *extra)
        assert result.exit_code == 0, result.output
        rows = [json.loads(l) for l in (tmp_path / name / "metrics.jsonl").read_text().splitlines()]
        runs[name] = ([r for r in rows if r.get("iteration") == 1][0],
                      Checkpoint.load(tmp_path / name / "model.pt").model.state_dict())
    (plain, plain_weights), (penalty, penalty_weights) = runs["plain"], runs["penalty"]
    for key in ("rollout/return", "rollout/success_rate", "rollout/revisits"):  # the same first rollout
        assert plain[key] == penalty[key], key
    assert penalty["rollout/revisits"] > 0  # NumberLine's random walk comes back to its frames
    assert any(not torch.equal(plain_weights[k], penalty_weights[k]) for k in plain_weights)
    assert json.loads((tmp_path / "penalty" / "config.json").read_text())["revisit_penalty"] == 0.5
    _one_line_exit_2(train(tmp_path / "bc", "--env", "numberline", "--method", "bc", "--revisit-penalty", "0.1"),
                     "--revisit-penalty applies to RL methods, not bc")
    _one_line_exit_2(train(tmp_path / "neg", "--env", "numberline", "--revisit-penalty", "-1"),
                     "Invalid value for '--revisit-penalty'")


def test_every_metric_name_written_is_one_the_module_documents(tmp_path):
    import re

    import training.train as train_module

    documented = set(re.findall(r"``([a-z_/]+)``", train_module.__doc__))
    written = set()
    for method in ("cerl", "dagger"):
        result = train(tmp_path / method, "--env", "numberline", "--method", method, "--budget", "30", "--iterations", "1")
        assert result.exit_code == 0, result.output
        for line in (tmp_path / method / "metrics.jsonl").read_text().splitlines():
            written |= set(json.loads(line))
    assert written - documented == set()
    assert {"bc_split", "beta", "ppo/approx_kl", "eval/success_rate"} <= written  # every phase was seen


def test_same_seed_same_run(tmp_path):
    args = ["--env", "frozenlake-4x4", "--method", "rl_f", "--er-coef", "0.1", "--budget", "30", "--iterations", "2"]
    for name in ("a", "b"):
        assert train(tmp_path / name, *args).exit_code == 0
    a, b = (Checkpoint.load(tmp_path / n / "model.pt") for n in ("a", "b"))
    for key, value in a.model.state_dict().items():
        assert torch.equal(value, b.model.state_dict()[key]), key
    timing = ("wall_time_s", "sps", "eval/inference_s_per_episode")
    strip = lambda p: [{k: v for k, v in json.loads(l).items() if k not in timing and not k.startswith("time/")}  # noqa: E731
                       for l in p.read_text().splitlines()]
    assert strip(tmp_path / "a" / "metrics.jsonl") == strip(tmp_path / "b" / "metrics.jsonl")


def test_rl_b_runs(tmp_path):
    result = train(tmp_path / "b", "--env", "frozenlake-4x4", "--method", "rl_b", "--iterations", "1",
                   "--minibatch-size", "8")
    assert result.exit_code == 0, result.output
    assert Checkpoint.load(tmp_path / "b" / "model.pt").model.config.critic == "image_query"
    assert json.loads((tmp_path / "b" / "config.json").read_text())["ppo"]["minibatch_size"] == 8
    rl = [json.loads(l) for l in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines() if '"rl"' in l]
    # one row per decision, and the untrained policy visits more than one condition on some of the
    # 16 env steps: more than RL_f's 4 epochs x 16 / 8 minibatches
    assert rl[-1]["ppo/gradient_steps"] > 4 * 16 // 8


def test_minibatches_gives_rl_f_and_rl_b_the_same_optimizer_steps(tmp_path):
    steps = {}
    for method in ("rl_f", "rl_b"):
        result = train(tmp_path / method, "--env", "frozenlake-4x4", "--method", method, "--iterations", "1",
                       "--minibatches", "3")
        assert result.exit_code == 0, result.output
        rl = [json.loads(l) for l in (tmp_path / method / "metrics.jsonl").read_text().splitlines() if '"rl"' in l]
        steps[method] = rl[-1]["ppo/gradient_steps"]
    assert steps == {"rl_f": 12, "rl_b": 12}  # 4 epochs x 3, though RL_b's rollout has more rows
    both = train(tmp_path / "x", "--env", "frozenlake-4x4", "--method", "rl_f", "--minibatch-size", "8", "--minibatches", "3")
    assert both.exit_code == 2 and "not both" in both.output


def test_resume_continues_without_buying_labels(tmp_path, monkeypatch):
    import training.train as train_module

    out = tmp_path / "run"
    args = ["--env", "frozenlake-4x4", "--method", "cerl", "--budget", "30", "--iterations", "4", "--eval-interval", "2"]
    real_evaluate, calls = train_module.evaluate, []

    def crash_on_third_eval(*a, **k):
        calls.append(1)
        if len(calls) == 3:  # evaluations: after BC, iteration 2, iteration 4
            raise _Killed  # the process dies in iteration 4, two iterations after its checkpoint
        return real_evaluate(*a, **k)

    monkeypatch.setattr(train_module, "evaluate", crash_on_third_eval)
    assert isinstance(train(out, *args).exception, _Killed)
    monkeypatch.setattr(train_module, "evaluate", real_evaluate)
    with (out / "metrics.jsonl").open("a") as fh:
        fh.write('{"phase": "rl", "iter')  # and a row the kill cut short
    stored = (out / "labels.sqlite").stat().st_size
    result = train(out, *args, "--resume")
    assert result.exit_code == 0, result.output
    rows = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows if r.get("phase") == "rl"] == [0, 1, 2, 3, 4]  # iteration 3 once
    assert all(r["labels_spent"] == 30 for r in rows if "labels_spent" in r)
    assert (out / "labels.sqlite").stat().st_size == stored


def test_resume_refuses_other_settings_and_fresh_runs_refuse_old_folders(tmp_path):
    args = ["--env", "numberline", "--method", "bc", "--budget", "10"]
    assert train(tmp_path / "r", *args).exit_code == 0
    again = train(tmp_path / "r", *args)
    assert again.exit_code == 2 and "already holds a run" in again.output
    changed = train(tmp_path / "r", "--env", "numberline", "--method", "bc", "--budget", "11", "--resume")
    assert changed.exit_code == 2 and "different settings (budget)" in changed.output


def test_reward_scale_is_kept_for_resume_and_old_folders_resume_unchanged(tmp_path):
    args = ["--env", "ezpoints", "--method", "rl_f", "--iterations", "2", "--normalize-rewards", "--target-kl", "0.05"]
    assert train(tmp_path / "n", *args).exit_code == 0
    config = json.loads((tmp_path / "n" / "config.json").read_text())
    assert config["normalize_rewards"] is True and config["ppo"]["target_kl"] == 0.05
    count = Checkpoint.load(tmp_path / "n" / "state.pt").extra["reward_rms"][2]
    assert count == pytest.approx(2 * 16, abs=1e-3)  # every env step of the 2 iterations of 16 (+ epsilon 1e-4)
    raw = train(tmp_path / "n", "--env", "ezpoints", "--method", "rl_f", "--iterations", "3", "--raw-rewards",
                "--target-kl", "0.05", "--resume")
    assert raw.exit_code == 2 and "normalize_rewards" in raw.output

    from training.train import changed_settings

    older = {k: v for k, v in config.items() if k != "normalize_rewards"}  # written before the setting existed
    older["ppo"] = {k: v for k, v in config["ppo"].items() if k not in ("target_kl", "value_loss")}
    off = {**config, "normalize_rewards": False, "ppo": {**config["ppo"], "target_kl": None, "value_loss": "mse"}}
    assert changed_settings(older, off) == [] and changed_settings(older, config) == ["normalize_rewards", "ppo"]


@pytest.mark.parametrize("content,message", [
    (b"hello", "not a torch checkpoint file"),
    (None, "holds pickled Python objects, not plain weights"),
])
def test_checkpoint_errors_are_one_line(tmp_path, content, message):
    from cerl_deploy.errors import CerlError

    path = tmp_path / "m.pt"
    if content is None:
        torch.save({"format": "cerl-checkpoint", "evil": _Evil()}, path)
    else:
        path.write_bytes(content)
    with pytest.raises(CerlError, match=message) as err:
        Checkpoint.load(path)
    assert "\n" not in str(err.value)


class _Killed(Exception):
    pass


class _Evil:
    def __reduce__(self):
        return (print, ("this must never run",))


def _one_line_exit_2(result, *needles):
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: ") and "Usage:" not in result.output, result.output
    for needle in needles:
        assert needle in lines[0], lines[0]


def test_usage_errors_and_bad_out_folders_are_one_line(tmp_path):
    base = ["--env", "numberline", "--method", "bc"]
    _one_line_exit_2(train(tmp_path / "a", *base, "--budget", "-1"), "--budget")
    _one_line_exit_2(train(tmp_path / "a", *base, "--image-size", "100000"), "--image-size")
    _one_line_exit_2(CliRunner().invoke(main, ["--env", "numberline"]), "--out")
    a_file = tmp_path / "file"
    a_file.write_text("x")
    _one_line_exit_2(train(a_file, *base), "file")
    _one_line_exit_2(train(a_file / "run", *base), "--out", "is a file, not a folder")
    _one_line_exit_2(train(tmp_path / "b", *base, "--tree", str(tmp_path)), "--tree")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_run_files_get_the_umask_mode(tmp_path):
    import os
    import stat

    before = os.umask(0o022)
    try:
        result = train(tmp_path / "run", "--env", "numberline", "--method", "bc", "--budget", "20")
        assert result.exit_code == 0, result.output
        for name in ("model.pt", "init.pt", "metrics.jsonl", "report.json", "config.json"):
            assert stat.S_IMODE((tmp_path / "run" / name).stat().st_mode) == 0o644, name
    finally:
        os.umask(before)


def test_json_alone_prints_the_final_report_on_stdout_and_task_still_works(tmp_path):
    """``--json``: one JSON document on stdout (the text report and notes go to stderr); the old
    ``--task`` spelling still trains, with one deprecation line."""
    result = CliRunner().invoke(main, ["--out", str(tmp_path / "r"), *TINY, "--task", "numberline", "--method", "bc",
                                       "--budget", "10", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["method"] == "bc" and report["task"] == "numberline" and report["labels_spent"] == 10
    assert report == json.loads((tmp_path / "r" / "report.json").read_text())
    assert "bc on numberline" in result.stderr
    assert [l for l in result.stderr.splitlines() if l.startswith("deprecated:")] == [
        "deprecated: --task is now --env (--task goes in the next release)"]


def test_a_dagger_folder_written_before_dagger_repeats_resumes_as_keep():
    from training.config import TrainArgs
    from training.train import changed_settings

    keep = json.loads(json.dumps(TrainArgs(task="frozenlake-4x4", method="dagger").resolved().to_dict()))  # as on disk
    once = TrainArgs(task="frozenlake-4x4", method="dagger", dagger_repeats="once").resolved().to_dict()
    older = {**keep, "dagger": {k: v for k, v in keep["dagger"].items() if k != "repeats"}}
    assert changed_settings(older, keep) == [] and changed_settings(older, once) == ["dagger"]
