import numpy as np
import pytest

from cerl_deploy.errors import CerlError
from training.compare import Curve, SeedCurves, compare, curves_table


def rl_rows(successes, grads_per_iteration, eval_every=1, initial=None):
    rows = [{"phase": "bc", "sup/val_accuracy": 0.5}]
    if initial is not None:
        rows.append({"phase": "rl", "iteration": 0, "env_steps": 0, "eval/success_rate": initial,
                     "eval/decision_accuracy": initial})
    for i, s in enumerate(successes, start=1):
        row = {"phase": "rl", "iteration": i, "env_steps": 100 * i, "ppo/gradient_steps": grads_per_iteration}
        if i % eval_every == 0:
            row.update({"eval/success_rate": s, "eval/decision_accuracy": s / 2})
        rows.append(row)
    rows.append({"phase": "final", "eval/success_rate": successes[-1]})
    return rows


def test_curve_counts_optimizer_steps_up_to_each_evaluation():
    curve = Curve.from_metrics(rl_rows([0.1, 0.2, 0.3, 0.4], grads_per_iteration=16, eval_every=2, initial=0.05))
    np.testing.assert_array_equal(curve.env_steps, [0, 200, 400])
    np.testing.assert_array_equal(curve.gradient_steps, [0, 32, 64])  # iterations between evaluations count too
    np.testing.assert_array_equal(curve.success, [0.05, 0.2, 0.4])
    np.testing.assert_array_equal(curve.accuracy, [0.05, 0.1, 0.2])


def test_a_resumed_run_counts_each_iteration_once_and_old_runs_have_no_optimizer_steps():
    rows = rl_rows([0.1, 0.2, 0.3], grads_per_iteration=16)
    rows.insert(3, dict(rows[3], **{"eval/success_rate": 0.9}))  # iteration 3 written twice: killed, resumed
    curve = Curve.from_metrics(rows)
    np.testing.assert_array_equal(curve.env_steps, [100, 200, 300])
    np.testing.assert_array_equal(curve.gradient_steps, [16, 32, 48])
    np.testing.assert_array_equal(curve.success, [0.1, 0.2, 0.3])  # the later row wins
    old = [{k: v for k, v in r.items() if k != "ppo/gradient_steps"} for r in rl_rows([0.5], 16)]
    assert np.isnan(Curve.from_metrics(old).gradient_steps).all()


def test_curve_without_rl_evaluations_is_an_error():
    with pytest.raises(CerlError, match="run/metrics.jsonl: no RL evaluations"):
        Curve.from_metrics([{"phase": "bc"}, {"phase": "final", "eval/success_rate": 1.0}], "run/metrics.jsonl")


def test_seeds_are_cut_to_the_steps_all_of_them_reached():
    short = Curve.from_metrics(rl_rows([0.2, 0.4], 10))
    long = Curve.from_metrics(rl_rows([0.4, 0.6, 0.8], 10))
    stacked = SeedCurves.stack([short, long])
    np.testing.assert_array_equal(stacked.env_steps, [100, 200])
    np.testing.assert_allclose(stacked.success, [[0.2, 0.4], [0.4, 0.6]])
    other_profile = Curve.from_metrics(rl_rows([0.1, 0.2], 10, eval_every=2))
    with pytest.raises(CerlError, match="different env steps"):
        SeedCurves.stack([short, other_profile])


def test_table_gives_mean_and_spread_over_seeds():
    a = SeedCurves.stack([Curve.from_metrics(rl_rows([0.2, 0.4], 16)), Curve.from_metrics(rl_rows([0.4, 0.8], 16))])
    b = SeedCurves.stack([Curve.from_metrics(rl_rows([0.5, 0.5], 48))] * 2)
    table = curves_table("frozenlake-4x4", {"RL_f": a, "RL_b": b})
    assert "| 200 | 60.0 ± 20.0 | 32 | 50.0 ± 0.0 | 96 |" in table
    # final successes 0.4 and 0.8: 0.6 +- 12.706 * 0.2828 / sqrt(2), clipped to [0, 1]; 0.5 twice: no spread
    assert "| RL_f | 2 | 60.0 ± 20.0 | [0.0, 100.0] | 30.00 ± 10.00 | 45.0 |" in table
    assert "| RL_b | 2 | 50.0 ± 0.0 | [50.0, 50.0] |" in table


def test_compare_runs_each_row_and_seed_once(tmp_path):
    tiny = dict(image_size=16, num_envs=2, rollout_steps=16, eval_episodes=2, eval_interval=1, iterations=2,
                precision="fp32")
    table = compare("frozenlake-4x4", ["RL_f", "RL_b"], [0, 1], tmp_path, **tiny)
    for row in ("rl_f", "rl_b"):
        for seed in (0, 1):
            assert (tmp_path / row / f"seed{seed}" / "report.json").exists()
    assert (tmp_path / "curves.png").stat().st_size > 0
    assert (tmp_path / "curves.md").read_text().strip() == table
    before = (tmp_path / "rl_f" / "seed0" / "metrics.jsonl").stat().st_mtime_ns
    assert compare("frozenlake-4x4", ["RL_f"], [0], tmp_path, **tiny).startswith("### frozenlake-4x4")
    assert (tmp_path / "rl_f" / "seed0" / "metrics.jsonl").stat().st_mtime_ns == before  # found, not rerun
    with pytest.raises(CerlError, match=r"other settings \(iterations\)"):
        compare("frozenlake-4x4", ["RL_f"], [0], tmp_path, **{**tiny, "iterations": 3})


def test_settings_that_cerl_train_refuses_are_refused_before_any_run(tmp_path):
    from click.testing import CliRunner

    from training.compare import main

    result = CliRunner().invoke(main, ["--env", "frozenlake-4x4", "--row", "RL_f", "--minibatch-size", "8",
                                       "--minibatches", "2", "--out", str(tmp_path)])
    assert result.exit_code == 2 and "not both" in result.output
    assert not any(tmp_path.iterdir())  # nothing was started


def test_rows_without_an_rl_phase_are_refused_before_any_run(tmp_path):
    from click.testing import CliRunner

    from training.compare import main

    result = CliRunner().invoke(main, ["--env", "numberline", "--row", "RL_f", "--row", "BC", "--out", str(tmp_path)])
    assert result.exit_code == 2 and "'BC' is not one of" in result.output
    assert not any(tmp_path.iterdir())


def test_cli_passes_the_profile_overrides_to_every_run(tmp_path, monkeypatch):
    from click.testing import CliRunner

    import training.compare as module

    seen = {}
    monkeypatch.setattr(module, "compare", lambda *args, **overrides: seen.update(overrides) or "table")
    result = CliRunner().invoke(module.main, ["--env", "frozenlake-4x4", "--row", "RL_f", "--profile", "paper",
                                              "--image-size", "64", "--num-envs", "16", "--minibatches", "4",
                                              "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert seen == {"image_size": 64, "num_envs": 16, "num_minibatches": 4, "progress": True}
