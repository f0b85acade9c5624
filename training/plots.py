"""Learning-curve and comparison plots (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from training.run_files import read_metrics  # noqa: E402


def plot_learning_curve(metrics_path: str | Path, png_path: str | Path, title: str) -> None:
    """Evaluation success rate and decision accuracy against env steps (RL), or a single point."""
    rows = [r for r in read_metrics(metrics_path) if "eval/success_rate" in r]
    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=120)
    rl = [r for r in rows if r.get("phase") == "rl"]
    if rl:
        steps = [r["env_steps"] for r in rl]
        ax.plot(steps, [r["eval/success_rate"] for r in rl], marker="o", label="success rate")
        ax.plot(steps, [r["eval/decision_accuracy"] for r in rl], marker="s", label="decision accuracy")
        ax.set_xlabel("env steps")
    final = [r for r in rows if r.get("phase") == "final"]
    if final:
        x = rl[-1]["env_steps"] if rl else 0
        ax.scatter([x], [final[-1]["eval/success_rate"]], color="C0", marker="*", s=150, zorder=3, label="final success")
        ax.scatter([x], [final[-1]["eval/decision_accuracy"]], color="C1", marker="*", s=150, zorder=3, label="final accuracy")
    ax.set_ylim(-0.02, 1.02)
    ax.set_ylabel("fraction (100 eval episodes)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(png_path)
    plt.close(fig)
