"""The learning curve draws what the run logged: BC's epochs, DAgger's iterations, RL's env steps."""

import json

from training.plots import plot_learning_curve


def write_rows(path, rows):
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


FINAL = {"phase": "final", "labels_spent": 30, "eval/success_rate": 0.97, "eval/decision_accuracy": 0.99,
         "eval/episodes": 100.0}


def test_bc_curve_shows_every_epoch_with_units_and_one_seed(tmp_path):
    epochs = [{"phase": "bc", "epoch": e, "sup/val_loss": 1.0 / e, "sup/val_accuracy": min(1.0, 0.5 + 0.1 * e)}
              for e in range(1, 8)]
    rows = [{"phase": "bc", "labels_spent": 30, "collect_episodes": 5}, *epochs,
            {"phase": "bc", "bc_best_epoch": 5, "bc_epochs_run": 7, "bc_split": [24, 3, 3]}, FINAL]
    png = tmp_path / "curve.png"
    drawn = plot_learning_curve(write_rows(tmp_path / "metrics.jsonl", rows), png, "bc on numberline", seed=0)
    assert png.stat().st_size > 0
    assert drawn["series"]["validation accuracy"] == (list(range(1, 8)), [r["sup/val_accuracy"] for r in epochs])
    assert drawn["series"]["validation loss"][1] == [r["sup/val_loss"] for r in epochs]
    assert drawn["best_epoch"] == 5
    assert drawn["title"] == "bc on numberline, 1 seed (seed 0): BC validation accuracy and loss per epoch"
    assert drawn["xlabel"].startswith("epoch") and "3 validation pairs" in drawn["ylabel"]
    # 97/100 successes: Wilson 95% interval 91.5%-99.0%
    assert drawn["final"] == ("final greedy evaluation: success 97% (95% CI 91.5-99.0%) over 100 episodes, "
                              "decision accuracy 99.0%")


def test_rl_curve_is_against_env_steps_and_dagger_against_labels(tmp_path):
    rl = [{"phase": "rl", "iteration": i, "env_steps": 16 * i, "eval/success_rate": 0.1 * i,
           "eval/decision_accuracy": 0.5, "eval/episodes": 3.0} for i in range(3)]
    drawn = plot_learning_curve(write_rows(tmp_path / "rl.jsonl", rl), tmp_path / "rl.png", "cerl on numberline")
    assert drawn["series"]["success rate"][0] == [0, 16, 32]
    assert drawn["xlabel"] == "env steps of PPO" and "3 evaluation episodes" in drawn["ylabel"]
    assert "1 seed" in drawn["title"] and "final" not in drawn
    dagger = [{"phase": "dagger", "iteration": i, "labels_spent": 100 * (i + 1), "val_accuracy": 0.8 + 0.05 * i}
              for i in range(3)]
    drawn = plot_learning_curve(write_rows(tmp_path / "d.jsonl", dagger), tmp_path / "d.png", "dagger on x", seed=2)
    assert drawn["series"]["validation accuracy"][0] == [100, 200, 300]
    assert drawn["xlabel"] == "expert labels bought" and "seed 2" in drawn["title"]
