"""Learning curves of Table 1 rows over several seeds, side by side at the same env steps.

    python -m training.compare --env frozenlake-4x4 --row RL_f --row RL_b --seed 0 --seed 1 --seed 2 \\
        --out runs/rl_f_vs_rl_b
    python -m training.compare --env frozenlake-4x4 --row RL_f --minibatch-size 64 --out runs/rl_f_mb64
    python -m training.compare --env frozenlake-4x4 --row RL_f --row RL_b --minibatches 4 --out runs/equal_steps
    python -m training.compare --env frozenlake-4x4 --row RL_f --row RL_b --seed 0 --profile paper \\
        --image-size 64 --num-envs 16 --out runs/paper64

Each (row, seed) is an ordinary ``cerl-train`` run in ``OUT/<task>/<row>/seed<k>``, skipped when its
``report.json`` exists, so an interrupted comparison continues where it stopped. Every row evaluates
at the same env-step counts (the profile fixes the rollout length), so the curves line up.

Writes ``OUT/<task>/curves.md`` (evaluation success and decision accuracy, mean and standard
deviation over seeds at every evaluated env-step count, with the optimizer steps taken to get
there, then a summary per row with the final success's 95% Student-t interval over seeds) and ``OUT/<task>/curves.png`` (success against env steps and
against optimizer steps: RL_b makes about n_t times as many optimizer steps per env step as RL_f,
one row per decision instead of one per step).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import click
import numpy as np

from cerl_deploy.cli import Command, emit_json, json_option, quiet_option, reports_errors, text_echo, version_option
from cerl_deploy.tasks import TASKS
from cerl_deploy.errors import CerlError
from cerl_deploy.stats import format_percent_interval, seed_summary
from training import options
from training.config import TrainArgs
from training.run_files import read_json, read_metrics
from training.table import ROWS, run_row, slug

RL_ROWS = [row for row, settings in ROWS.items() if settings["method"] not in ("bc", "dagger")]


@dataclass
class Curve:
    """One run's evaluation curve: arrays over its evaluations (iteration 0 = the initial policy, if any)."""

    env_steps: np.ndarray
    gradient_steps: np.ndarray
    success: np.ndarray
    accuracy: np.ndarray

    @classmethod
    def from_metrics(cls, rows: list[dict], source: str | Path = "metrics") -> "Curve":
        """From ``metrics.jsonl`` rows. A resumed run may repeat iterations: the last row of each counts.
        Runs written before ``ppo/gradient_steps`` existed get NaN optimizer steps."""
        by_iteration = {r["iteration"]: r for r in rows if r.get("phase") == "rl"}
        steps, grads, success, accuracy = [], [], [], []
        total_grads = 0.0
        for _, r in sorted(by_iteration.items()):
            total_grads += r.get("ppo/gradient_steps", 0 if r["iteration"] == 0 else float("nan"))
            if "eval/success_rate" in r:
                steps.append(r["env_steps"])
                grads.append(total_grads)
                success.append(r["eval/success_rate"])
                accuracy.append(r["eval/decision_accuracy"])
        if not steps:
            raise CerlError(f"{source}: no RL evaluations")
        return cls(*(np.asarray(a, dtype=float) for a in (steps, grads, success, accuracy)))


@dataclass
class SeedCurves:
    """The curves of one row over its seeds, cut to the env steps every seed reached."""

    env_steps: np.ndarray
    gradient_steps: np.ndarray  # [seeds, evals]
    success: np.ndarray  # [seeds, evals]
    accuracy: np.ndarray  # [seeds, evals]

    @classmethod
    def stack(cls, curves: list[Curve]) -> "SeedCurves":
        n = min(len(c.env_steps) for c in curves)
        steps = curves[0].env_steps[:n]
        if any(not np.array_equal(c.env_steps[:n], steps) for c in curves):
            raise CerlError("the seeds evaluated at different env steps (different profiles?)")
        take = lambda name: np.stack([getattr(c, name)[:n] for c in curves])  # noqa: E731
        return cls(steps, take("gradient_steps"), take("success"), take("accuracy"))


def curves_table(task: str, rows: dict[str, SeedCurves]) -> str:
    """Markdown: success % (mean +- std over seeds) and optimizer steps per row at each env-step count."""
    seeds = {name: len(c.success) for name, c in rows.items()}
    head = " | ".join(f"{name} success % ({seeds[name]} seeds) | {name} optimizer steps" for name in rows)
    lines = [f"### {task}: evaluation success at the same env steps", "",
             f"| env steps | {head} |", "|---|" + "---|---|" * len(rows)]
    common = min(len(c.env_steps) for c in rows.values())
    reference = next(iter(rows.values())).env_steps
    for k in range(common):
        cells = []
        for c in rows.values():
            cells += [f"{100 * c.success[:, k].mean():.1f} ± {100 * c.success[:, k].std():.1f}",
                      f"{c.gradient_steps[:, k].mean():,.0f}"]
        lines.append(f"| {reference[k]:,.0f} | " + " | ".join(cells) + " |")
    lines += ["", "| row | seeds | final success % | final success 95% CI % (Student t over seeds) | "
              "final decision accuracy % | mean success over the curve % |",
              "|---|---|---|---|---|---|"]
    for name, c in rows.items():
        final, acc = 100 * c.success[:, -1], 100 * c.accuracy[:, -1]
        interval = seed_summary(c.success[:, -1], bounds=(0.0, 1.0))
        lines.append(f"| {name} | {len(final)} | {final.mean():.1f} ± {final.std():.1f} | "
                     f"{format_percent_interval(interval.low, interval.high)} | "
                     f"{acc.mean():.2f} ± {acc.std():.2f} | {100 * c.success.mean():.1f} |")
    return "\n".join(lines)


def plot_curves(task: str, rows: dict[str, SeedCurves], path: Path,
                raw: dict[str, list[Curve]] | None = None) -> None:
    """Write :func:`curves_figure` to ``path``."""
    fig = curves_figure(task, rows, raw)
    import matplotlib.pyplot as plt

    fig.savefig(path)
    plt.close(fig)


def curves_figure(task: str, rows: dict[str, SeedCurves], raw: dict[str, list[Curve]] | None = None):
    """Success against env steps (left) and optimizer steps (right), one colour per row.

    Where every seed reached: the mean, with a min..max band only when there are two seeds or more
    (a single seed is drawn as itself and labelled "1 seed"). ``raw`` (each row's uncut curves)
    adds the tail that only some seeds reached, dashed, after a dotted line where the seed count
    drops, with the count at each of its points.
    """
    from training.plots import count_axis, seeds_text  # first: it selects the headless backend

    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), dpi=110, sharey=True)
    counts = []
    for k, (name, c) in enumerate(rows.items()):
        color, n = f"C{k}", len(c.success)
        counts.append(n)
        mean = 100 * c.success.mean(0)
        label = f"{name}: mean of {n} seeds, band = min..max" if n > 1 else f"{name}: 1 seed"
        axes[0].plot(c.env_steps, mean, color=color, marker="o", ms=3, label=label)
        if n > 1:
            axes[0].fill_between(c.env_steps, 100 * c.success.min(0), 100 * c.success.max(0), color=color, alpha=0.15)
        tail = _tail(raw.get(name, []) if raw else [], len(c.env_steps))
        if tail is not None:
            steps, means, seeds = tail
            counts += seeds
            axes[0].axvline(c.env_steps[-1], color=color, ls=":", lw=1)
            axes[0].plot(np.r_[c.env_steps[-1], steps], np.r_[mean[-1], means], color=color, ls="--", marker="o",
                         ms=3, mfc="white", label=f"{name}: tail reached by fewer seeds ({seeds_text(seeds)})")
            for x, y, m in zip(steps, means, seeds):
                axes[0].annotate(f"{m}", (x, y), textcoords="offset points", xytext=(0, 5), ha="center",
                                 fontsize=7, color=color)
        for seed_success, seed_grads in zip(c.success, c.gradient_steps):
            axes[1].plot(seed_grads, 100 * seed_success, color=color, alpha=0.5 if n > 1 else 1.0, lw=1)
        if n > 1:
            axes[1].plot(c.gradient_steps.mean(0), mean, color=color, lw=2, label=f"{name}: mean of {n} seeds")
        else:
            axes[1].lines[-1].set_label(f"{name}: 1 seed")
    axes[0].set_title(f"{task}: success against env steps", fontsize=10)
    axes[1].set_title(f"{task}: success against optimizer steps (thin: one line per seed)", fontsize=10)
    axes[0].set_xlabel("env steps")
    axes[1].set_xlabel("optimizer steps (gradient updates)")
    axes[0].set_ylabel("greedy evaluation success (%)")
    for ax in axes:
        ax.set_ylim(-2, 102)
        count_axis(ax.xaxis)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    fig.suptitle(f"{task}: evaluation success of {', '.join(rows)} ({seeds_text(counts)})", fontsize=11)
    fig.tight_layout()
    return fig


def _tail(curves: list[Curve], common: int) -> tuple[np.ndarray, np.ndarray, list[int]] | None:
    """The evaluations after the first ``common`` that only some of ``curves`` reached: env steps,
    mean success (%) over the seeds that reached each, and how many did."""
    longest = max((len(c.env_steps) for c in curves), default=0)
    if longest <= common:
        return None
    steps, means, seeds = [], [], []
    for k in range(common, longest):
        reached = [c for c in curves if len(c.env_steps) > k]
        steps.append(reached[0].env_steps[k])
        means.append(100 * float(np.mean([c.success[k] for c in reached])))
        seeds.append(len(reached))
    return np.asarray(steps), np.asarray(means), seeds


OPTION_GROUPS = [
    ("Runs", ("task", "rows", "seeds", "profile")),
    ("PPO", ("iterations", "num_envs", "minibatch_size", "num_minibatches", "normalize_rewards", "value_loss",
             "image_size", "image_encoder", "critic_warmup", "revisit_penalty")),
    ("Evaluation", ("eval_interval",)),
    ("Runtime", ("threads",)),
    ("Output", ("out",)),
]


@click.command(cls=Command, option_groups=OPTION_GROUPS, renamed={"--task": "--env"},
               context_settings={"help_option_names": ["-h", "--help"]})
@version_option("python -m training.compare")
@click.option("--env", "task", required=True, type=click.Choice(list(TASKS)), help="Built-in task.")
@click.option("--row", "rows", multiple=True, required=True, type=click.Choice(RL_ROWS),
              help="A Table 1 row with an RL phase (BC and DAgger have no learning curve).")
@click.option("--seed", "seeds", multiple=True, type=int, default=(0, 1, 2), show_default=True)
@click.option("-o", "--out", type=click.Path(file_okay=False), default="runs/compare", show_default=True)
@options.profile
@options.threads
@options.rl_settings
@json_option("every run's report ({row: {seed: report}})")
@quiet_option
@reports_errors
def main(task, rows, seeds, out, profile, threads, json_path, quiet, **settings) -> None:
    """Run every (row, seed), then write OUT/TASK/curves.md and OUT/TASK/curves.png.

    \b
    Examples:
      python -m training.compare --env frozenlake-4x4 --row RL_f --row RL_b --seed 0 --seed 1 --out runs/cmp
      python -m training.compare --env numberline --row CERL --minibatches 4 --out runs/cmp-mb4
    """
    folder = Path(out) / task
    overrides = {k: v for k, v in settings.items() if v is not None}  # the options are named after TrainArgs fields
    try:  # cerl-train's own checks of the settings, before any run starts
        TrainArgs(task=task, profile=profile, **overrides).resolved()
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    table = compare(task, rows, seeds, folder, profile, threads, progress=not quiet, **overrides)
    say = text_echo(json_path)  # --json: stdout holds the JSON alone
    say(table)
    say(f"wrote {folder / 'curves.md'} and {folder / 'curves.png'}")
    if json_path is not None:
        reports = {row: {str(seed): read_json(folder / slug(row) / f"seed{seed}" / "report.json") for seed in seeds}
                   for row in rows}
        emit_json(json_path, reports, say)


def compare(task: str, rows, seeds, folder: Path, profile: str = "cpu", threads: int | None = None,
            progress: bool = True, **overrides) -> str:
    """Run (or find) every (row, seed) in ``folder``, write the table and the plot; returns the table."""
    curves, raw = {}, {}
    for row in rows:
        runs = []
        for seed in seeds:
            run = folder / slug(row) / f"seed{seed}"
            run_row(task, row, run, seed, profile, threads, progress=progress, **overrides)
            runs.append(Curve.from_metrics(read_metrics(run / "metrics.jsonl"), run / "metrics.jsonl"))
        curves[row], raw[row] = SeedCurves.stack(runs), runs
    table = curves_table(task, curves)
    (folder / "curves.md").write_text(table + "\n")
    plot_curves(task, curves, folder / "curves.png", raw)
    return table

if __name__ == "__main__":
    main()
