"""Learning-curve and comparison plots (matplotlib, headless).

:func:`plot_learning_curve` draws what the run logged: the RL evaluations against env steps; or,
for a run without RL, BC's per-epoch validation accuracy and loss against epochs, or DAgger's
validation accuracy per iteration against labels bought. The final evaluation is named in the
figure with its 95% Wilson interval. A run folder is one seed, and the title says so.

Shared by every figure of the project (:mod:`training.compare`, :mod:`training.table`,
:mod:`training.sweep`): :func:`count_axis` (ticks as plain counts, 1.5k, 2M: never an offset or a
``1e6`` multiplier) and :func:`seeds_text` (how many seeds a figure shows, said the same way).
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import Formatter  # noqa: E402

from cerl_deploy.stats import wilson_interval  # noqa: E402
from training.run_files import read_metrics  # noqa: E402


def format_count(x: float, step: float | None = None) -> str:
    """``800``, ``1.5k``, ``2M``: a tick label for a count (env steps, labels, optimizer steps);
    ``step`` (the tick spacing) sets the decimals, so that close ticks (1.002M, 1.004M) differ."""
    for scale, suffix in ((1e6, "M"), (1e3, "k"), (1.0, "")):
        if abs(x) >= scale or scale == 1.0:
            if step is None or step <= 0:
                return f"{x / scale:.3g}{suffix}"
            decimals = max(0, math.ceil(-math.log10(step / scale) - 1e-9))
            text = f"{x / scale:.{decimals}f}"
            return (text.rstrip("0").rstrip(".") if "." in text else text) + suffix
    raise AssertionError("unreachable")


class CountFormatter(Formatter):
    """Tick labels from :func:`format_count`, with the decimals the tick spacing needs."""

    ticks: list[float] = []

    def set_locs(self, locs) -> None:  # the axis hands over its tick positions before labelling them
        self.ticks = sorted(float(v) for v in locs)

    def __call__(self, x: float, pos: object = None) -> str:
        steps = [b - a for a, b in zip(self.ticks, self.ticks[1:]) if b > a]
        return format_count(x, min(steps) if steps else None)


def count_axis(axis) -> None:
    """Label ``axis`` (``ax.xaxis``) with plain counts, no offset or multiplier above the axis."""
    axis.set_major_formatter(CountFormatter())


def seeds_text(counts) -> str:
    """``1 seed``, ``3 seeds`` or ``2-3 seeds`` for the seed counts behind a figure's parts."""
    counts = sorted(set(int(c) for c in counts))
    if not counts:
        return "no seeds"
    low, high = counts[0], counts[-1]
    return f"{low} seed" + ("s" if high != 1 else "") if low == high else f"{low}-{high} seeds"


def plot_learning_curve(metrics_path: str | Path, png_path: str | Path, title: str, seed: int | None = None) -> dict:
    """Write the run's learning curve to ``png_path``; returns what was drawn (title, axis labels,
    ``series``: name -> (x, y)), for tests and callers that want the numbers.

    ``title`` names the run (``"bc on numberline"``); ``seed`` is the run's seed.
    """
    fig, drawn = learning_curve_figure(metrics_path, title, seed)
    fig.savefig(png_path)
    plt.close(fig)
    return drawn


def learning_curve_figure(metrics_path: str | Path, title: str, seed: int | None = None):
    """The figure :func:`plot_learning_curve` saves, and what was drawn (the caller closes it)."""
    rows = read_metrics(metrics_path)
    runs = "1 seed" + (f" (seed {seed})" if seed is not None else "")
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    drawn: dict = {"series": {}}
    rl = [r for r in rows if r.get("phase") == "rl" and "eval/success_rate" in r]
    epochs = [r for r in rows if r.get("phase") == "bc" and "epoch" in r]
    dagger = [r for r in rows if r.get("phase") == "dagger"]
    if rl:
        _rl_curve(ax, rl, drawn)
        drawn["title"] = f"{title}, {runs}: greedy evaluation during PPO"
    elif epochs:
        _epoch_curve(ax, epochs, [r for r in rows if r.get("phase") == "bc" and "bc_best_epoch" in r], drawn)
        drawn["title"] = f"{title}, {runs}: BC validation accuracy and loss per epoch"
    elif dagger:
        _dagger_curve(ax, dagger, drawn)
        drawn["title"] = f"{title}, {runs}: DAgger validation accuracy per iteration"
    else:
        drawn["title"] = f"{title}, {runs}: nothing logged per step"
    final = [r for r in rows if r.get("phase") == "final" and "eval/success_rate" in r]
    if final:
        drawn["final"] = _final_note(fig, final[-1])
    ax.set_title(drawn["title"], fontsize=9)
    drawn["xlabel"], drawn["ylabel"] = ax.get_xlabel(), ax.get_ylabel()
    ax.grid(alpha=0.3)
    count_axis(ax.xaxis)  # env steps, epochs or labels: plain counts
    fig.tight_layout(rect=(0, 0.07 if final else 0, 1, 1))
    return fig, drawn


def _rl_curve(ax, rl: list[dict], drawn: dict) -> None:
    steps = [r["env_steps"] for r in rl]
    for name, marker, label in (("eval/success_rate", "o", "success rate"),
                                ("eval/decision_accuracy", "s", "decision accuracy")):
        values = [r[name] for r in rl]
        ax.plot(steps, values, marker=marker, label=label)
        drawn["series"][label] = (steps, values)
    episodes = int(rl[-1].get("eval/episodes", 0))
    ax.set_xlabel("env steps of PPO")
    ax.set_ylabel(f"fraction ({episodes} evaluation episodes)" if episodes else "fraction")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(loc="lower right", fontsize=8)


def _epoch_curve(ax, epochs: list[dict], fits: list[dict], drawn: dict) -> None:
    x = [r["epoch"] for r in epochs]
    accuracy = [r["sup/val_accuracy"] for r in epochs]
    loss = [r["sup/val_loss"] for r in epochs]
    val_rows = fits[-1]["bc_split"][1] if fits and fits[-1].get("bc_split") else None
    ax.plot(x, accuracy, color="C0", marker="." if len(x) < 40 else None, label="validation accuracy")
    ax.set_xlabel("epoch (passes over the BC training pairs)")
    ax.set_ylabel(f"accuracy (fraction of {val_rows} validation pairs)" if val_rows else "validation accuracy (fraction)")
    ax.set_ylim(-0.02, 1.02)
    twin = ax.twinx()
    twin.plot(x, loss, color="C1", marker="." if len(x) < 40 else None, label="validation loss")
    twin.set_ylabel("cross-entropy loss (nats per pair)")
    drawn["series"]["validation accuracy"] = (x, accuracy)
    drawn["series"]["validation loss"] = (x, loss)
    handles = ax.get_lines() + twin.get_lines()
    if fits:
        best = fits[-1]["bc_best_epoch"]
        handles.append(ax.axvline(best, color="0.4", linestyle="--", linewidth=1, label=f"weights kept (epoch {best})"))
        drawn["best_epoch"] = best
    ax.legend(handles=handles, labels=[h.get_label() for h in handles], loc="center right", fontsize=8)


def _dagger_curve(ax, dagger: list[dict], drawn: dict) -> None:
    x = [r["labels_spent"] for r in dagger]
    accuracy = [r["val_accuracy"] for r in dagger]
    ax.plot(x, accuracy, marker="o", label="validation accuracy of the refit")
    drawn["series"]["validation accuracy"] = (x, accuracy)
    ax.set_xlabel("expert labels bought")
    ax.set_ylabel("validation accuracy (fraction)")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(loc="lower right", fontsize=8)


def _final_note(fig, row: dict) -> str:
    """One line under the axes: the final evaluation, success with its 95% Wilson interval."""
    episodes = int(row.get("eval/episodes", 0))
    success = row["eval/success_rate"]
    text = f"final greedy evaluation: success {100 * success:.0f}%"
    if episodes:
        lo, hi = wilson_interval(round(success * episodes), episodes)
        text += f" (95% CI {100 * lo:.1f}-{100 * hi:.1f}%) over {episodes} episodes"
    accuracy = row.get("eval/decision_accuracy")
    if accuracy is not None and accuracy == accuracy:  # NaN when the oracle cannot grade the tree
        text += f", decision accuracy {100 * accuracy:.1f}%"
    fig.text(0.01, 0.015, text, fontsize=8, color="0.25")
    return text
