"""The figures say what they show: titles naming task, method and metric, units on the axes,
plain counts on x (no offset), value labels on bars, and the seed count told honestly (no band
from one seed; a tail that fewer seeds reached is marked). Checked on the matplotlib objects."""

from __future__ import annotations

import json

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.collections import PolyCollection

from training.compare import Curve, SeedCurves, curves_figure
from training.plots import format_count, learning_curve_figure, seeds_text
from training.sweep import sweep_figure
from training.table import table_figure


@pytest.fixture(autouse=True)
def close_figures():
    yield
    plt.close("all")


def curve(n: int, success: float, step: int = 500_000) -> Curve:
    steps = np.arange(1, n + 1, dtype=float) * step
    return Curve(steps, steps / 10, np.full(n, success), np.full(n, 0.9))


def bands(ax) -> list:
    return [c for c in ax.collections if isinstance(c, PolyCollection)]


def test_counts_and_seed_counts_are_written_plainly():
    assert [format_count(x) for x in (0, 800, 1500, 20_000, 2_000_000, 1_250_000)] == [
        "0", "800", "1.5k", "20k", "2M", "1.25M"]
    assert [seeds_text(c) for c in ([1], [3, 3], [2, 3, 3], [])] == ["1 seed", "3 seeds", "2-3 seeds", "no seeds"]


def test_learning_curve_has_units_and_no_offset(tmp_path):
    rows = [{"phase": "rl", "iteration": i, "env_steps": 1_000_000 + 2_000 * i, "eval/success_rate": 0.1 * i,
             "eval/decision_accuracy": 0.5, "eval/episodes": 100.0} for i in range(4)]
    path = tmp_path / "m.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    fig, drawn = learning_curve_figure(path, "cerl on numberline", seed=0)
    ax = fig.axes[0]
    assert ax.get_title() == "cerl on numberline, 1 seed (seed 0): greedy evaluation during PPO"
    assert ax.get_xlabel() == "env steps of PPO" and "100 evaluation episodes" in ax.get_ylabel()
    fig.canvas.draw()
    assert ax.xaxis.get_offset_text().get_text() == ""  # 1,000,000 + 2,000 i would otherwise get "+1e6"
    labels = [t.get_text() for t in ax.get_xticklabels() if t.get_text()]
    assert len(set(labels)) == len(labels) > 1 and "1.002M" in labels, labels  # close ticks stay distinct


def test_one_seed_has_no_band_and_says_so():
    fig = curves_figure("numberline", {"RL_f": SeedCurves.stack([curve(3, 0.5)])})
    left, right = fig.axes
    assert not bands(left)
    assert [line.get_label() for line in left.get_lines()] == ["RL_f: 1 seed"]
    assert "1 seed" in fig._suptitle.get_text() and "numberline" in fig._suptitle.get_text()
    assert "band" not in fig._suptitle.get_text()
    assert left.get_xlabel() == "env steps" and left.get_ylabel() == "greedy evaluation success (%)"
    assert right.get_xlabel().startswith("optimizer steps")
    assert "success against env steps" in left.get_title()


def test_several_seeds_have_a_band_and_a_tail_of_fewer_seeds_is_marked():
    runs = [curve(5, 0.6), curve(5, 0.8), curve(3, 0.7)]  # the third seed stopped after 3 evaluations
    fig = curves_figure("frozenlake-4x4", {"RL_b": SeedCurves.stack(runs)}, raw={"RL_b": runs})
    left = fig.axes[0]
    assert len(bands(left)) == 1
    labels = [line.get_label() for line in left.get_lines()]
    assert "RL_b: mean of 3 seeds, band = min..max" in labels
    tail = next(line for line in left.get_lines() if "tail" in line.get_label())
    assert tail.get_label() == "RL_b: tail reached by fewer seeds (2 seeds)" and tail.get_linestyle() == "--"
    assert list(tail.get_xdata()) == [1_500_000, 2_000_000, 2_500_000]  # from the last common point on
    assert np.allclose(tail.get_ydata()[1:], 70.0)  # the mean of the two seeds that reached
    assert any(line.get_linestyle() == ":" and list(line.get_xdata()) == [1_500_000] * 2 for line in left.get_lines())
    assert {t.get_text() for t in left.texts} == {"2"}  # the seed count at each tail point
    assert "2-3 seeds" in fig._suptitle.get_text()


def test_table_bars_carry_their_values_and_the_title_the_seed():
    report = {"success_rate": 0.97, "decision_accuracy": 0.9912, "eval_episodes": 100}
    results = {"numberline": {"BC": report, "RL_f": {**report, "success_rate": 0.5}}}
    fig = table_figure(results, seed=3)
    success, accuracy = fig.axes
    assert sorted(t.get_text() for t in success.texts) == ["50.0", "97.0"]
    assert sorted(t.get_text() for t in accuracy.texts) == ["99.1", "99.1"]
    assert success.get_xlabel() == "greedy success rate (%)" and "decision accuracy" in accuracy.get_xlabel()
    title = fig._suptitle.get_text()
    assert "numberline" in title and "1 seed (seed 3)" in title and "100 evaluation episodes" in title


def test_sweep_panels_say_their_seed_counts():
    rows = [{"task": "numberline", "row": "BC", "seeds": [0], "mean": 0.9, "ci95": [0.8, 0.95]},
            {"task": "numberline", "row": "RL_f", "seeds": [0, 1, 2], "mean": 0.5, "ci95": [0.3, 0.7]}]
    runs = [{"task": "numberline", "row": "BC", "success_rate": 0.9}] + [
        {"task": "numberline", "row": "RL_f", "success_rate": s} for s in (0.4, 0.5, 0.6)]
    fig = sweep_figure({"rows": rows, "runs": runs})
    ax = fig.axes[0]
    assert ax.get_title() == "numberline: greedy success, 1-3 seeds"
    assert [t.get_text() for t in ax.get_yticklabels()] == ["BC (1 seed)", "RL_f"]
    assert ax.get_xlabel() == "evaluation success (%)"
