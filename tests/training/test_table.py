import pytest

from training.table import markdown_table


def test_markdown_rows_and_runs_without_the_distinct_metric():
    base = {"success_rate": 0.97, "decision_accuracy": 0.97561, "wall_time_s": 484.2, "mean_sps": 523.4,
            "labels_spent": 1000}
    table = markdown_table({"frozenlake-4x4": {"CERL": {**base, "distinct_decision_accuracy": 0.971, "eval_episodes": 100},
                                               "BC": {**base, "mean_sps": None}}})
    lines = table.splitlines()
    assert lines[0].count("|") == lines[1].count("|") == 9
    # 97/100: Wilson 95% [91.55, 98.97]; a report without its episode count gets no interval
    assert lines[2] == "| frozenlake-4x4 | CERL | 97.0 [91.5, 99.0] | 97.56 | 97.10 | 484 | 523 | 1000 |"
    assert lines[3] == "| frozenlake-4x4 | BC | 97.0 | 97.56 | - | 484 | - | 1000 |"


def test_cli_passes_the_ppo_options_to_every_row(tmp_path, monkeypatch):
    from click.testing import CliRunner

    import training.table as module

    calls = []

    def fake_run_row(task, row, folder, seed, profile, threads, progress=True, **overrides):
        calls.append((task, row, seed, profile, threads, overrides))
        return {"success_rate": 1.0, "decision_accuracy": 1.0, "wall_time_s": 1.0, "mean_sps": 1.0, "labels_spent": 0}

    monkeypatch.setattr(module, "run_row", fake_run_row)
    result = CliRunner().invoke(module.main, ["--env", "numberline", "--row", "BC", "--row", "RL_f", "--seed", "3",
                                              "--threads", "1", "--value-loss", "mse", "--raw-rewards",
                                              "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    options = {"value_loss": "mse", "normalize_rewards": False}
    assert calls == [("numberline", "BC", 3, "cpu", 1, options), ("numberline", "RL_f", 3, "cpu", 1, options)]
    assert (tmp_path / "table.md").read_text().count("| numberline |") == 2


def test_cli_json_prints_every_report_on_stdout_alone(tmp_path, monkeypatch):
    import json

    from click.testing import CliRunner

    import training.table as module

    report = {"success_rate": 0.5, "decision_accuracy": 0.75, "wall_time_s": 1.0, "mean_sps": 1.0, "labels_spent": 7}
    seen = []

    def fake_run_row(task, row, folder, seed, profile, threads, progress=True, **overrides):
        seen.append(progress)
        return dict(report)

    monkeypatch.setattr(module, "run_row", fake_run_row)
    result = CliRunner().invoke(module.main, ["--env", "numberline", "--row", "BC", "--out", str(tmp_path),
                                              "--json", "-q"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout) == {"numberline": {"BC": report}}
    assert seen == [False]  # -q: no progress bars in the runs


def test_a_sweeps_dagger_schedule_reaches_the_dagger_rows_and_no_other():
    from training.config import TrainArgs
    from training.table import ROWS, row_overrides

    schedule = {"dagger_beta0": 0.5, "dagger_alpha": 0.9, "dagger_quota": 40, "dagger_repeats": "once",
                "iterations": 3}
    betas = {row: TrainArgs(task="frozenlake-4x4", **ROWS[row], **row_overrides(row, schedule)).resolved().dagger.beta0
             for row in ROWS}  # no row refuses the sweep's settings
    assert {row for row, beta in betas.items() if beta == 0.5} == {"DAgger", "init_DA + RL_f + ER 0.1"}
    assert all(row_overrides(row, schedule)["iterations"] == 3 for row in ROWS)


@pytest.mark.parametrize("option, value", [("critic_warmup", 2), ("revisit_penalty", 0.1)])
def test_a_sweeps_rl_phase_option_reaches_the_rl_rows_and_no_other(option, value):
    from training.config import TrainArgs
    from training.table import ROWS, row_overrides

    values = {row: getattr(TrainArgs(task="frozenlake-4x4", **ROWS[row], **row_overrides(row, {option: value}))
                           .resolved(), option) for row in ROWS}  # BC and DAgger would refuse it
    assert {row for row, got in values.items() if got == value} == set(ROWS) - {"BC", "DAgger"}
