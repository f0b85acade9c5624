"""Reproduce rows of the paper's Table 1: run each (task, method) and tabulate and plot the results.

    python -m training.table --env frozenlake-4x4 --env numberline --out runs/table1

Each row is an ordinary ``cerl-train`` run in ``OUT/<task>/<row>``; a row whose ``report.json``
exists is not run again, so an interrupted table continues where it stopped. The table goes to
``OUT/table.md`` (and stdout), the plot to ``OUT/table.png``.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import click

from cerl_deploy.cli import Command, emit_json, json_option, quiet_option, reports_errors, text_echo, version_option
from cerl_deploy.jsonio import write_json
from cerl_deploy.tasks import TASKS
from cerl_deploy.errors import CerlError
from cerl_deploy.stats import format_percent_interval, successes_of, wilson_interval
from cerl_deploy.tree import TreeSpec
from training import options
from training.config import TrainArgs
from training.run_files import read_json, read_metrics

# (row name as in Table 1, TrainArgs overrides)
ROWS: dict[str, dict] = {
    "BC": {"method": "bc"},
    "DAgger": {"method": "dagger"},
    "RL_b": {"method": "rl_b"},
    "RL_f": {"method": "rl_f"},
    "init_BC + RL_f + ER 1.0": {"method": "rl_f", "init": "bc", "er_coef": 1.0},
    "init_BC + RL_f + ER 0.1 (CERL)": {"method": "cerl"},
    "RL_f + ER 0.1 (no init)": {"method": "rl_f", "er_coef": 0.1},
    "init_BC + RL_f (no ER)": {"method": "rl_f", "init": "bc"},
    "init_DA + RL_f + ER 0.1": {"method": "rl_f", "init": "dagger", "er_coef": 0.1},
}


DAGGER_OPTIONS = ("dagger_beta0", "dagger_alpha", "dagger_quota", "dagger_repeats")
"""DAgger's schedule: in a multi-row sweep it is the DAgger rows' (``cerl-train`` refuses it elsewhere)."""
RL_PHASE_OPTIONS = ("critic_warmup", "revisit_penalty")
"""Schedules of the RL phase: in a multi-row sweep they are the RL rows' (``cerl-train`` refuses them on BC
and DAgger)."""
LOOP_OPTIONS = ("loop_labels", "loop_episodes", "loop_share")
"""The loop rounds (:mod:`training.loop_labels`): in a multi-row sweep they are the rows with RL and ER's."""


def row_overrides(row: str, overrides: dict) -> dict:
    """The overrides that ``row`` takes: all, less DAgger's schedule on a row that runs no DAgger, the
    RL phase's on a row without one, and the loop rounds' on a row without RL and ER."""
    settings = ROWS[row]
    dropped = set()
    if "dagger" not in (settings.get("method"), settings.get("init")):
        dropped.update(DAGGER_OPTIONS)
    if settings["method"] in ("bc", "dagger"):
        dropped.update(RL_PHASE_OPTIONS)
    if not (settings["method"] == "cerl" or settings.get("er_coef")):
        dropped.update(LOOP_OPTIONS)
    return {k: v for k, v in overrides.items() if k not in dropped}


def slug(row: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in row.lower()).strip("_")


def run_row(task: str, row: str, folder: Path, seed: int, profile: str, threads: int | None = None,
            progress: bool = True, **overrides) -> dict:
    """One Table 1 row as a ``cerl-train`` run in ``folder``; ``overrides`` are further TrainArgs fields.

    A finished run found in ``folder`` is returned as it is, after checking that it was trained
    with the same settings (a CerlError names the ones that differ).
    """
    from training.train import changed_settings, default_tree, run_config, train

    args = TrainArgs(task=task, seed=seed, out=str(folder), profile=profile, threads=threads, **ROWS[row],
                     **row_overrides(row, overrides))
    report_path = folder / "report.json"
    if report_path.exists():
        config = run_config(args.resolved(), TreeSpec.load(default_tree(task)))
        changed = changed_settings(read_json(folder / "config.json"), config)
        if changed:
            raise CerlError(f"{folder}: a finished run with other settings ({', '.join(changed)}); use another --out")
        return read_json(report_path)
    start, resumed = time.time(), (folder / "config.json").exists()
    report = train(replace(args, resume=resumed), progress=progress)
    sps = [m["sps"] for m in read_metrics(folder / "metrics.jsonl") if "sps" in m]
    # a resumed run's wall time is this process's only: the killed one's is not on record
    report.update(wall_time_s=round(time.time() - start, 1), resumed=resumed,
                  mean_sps=round(sum(sps) / len(sps), 1) if sps else None)
    write_json(report_path, report)
    return report


def success_cell(report: dict) -> str:
    """``97.0 [91.5, 98.8]``: the success rate (%) and its 95% Wilson interval over the evaluation episodes."""
    rate, episodes = report["success_rate"], report.get("eval_episodes")  # older reports lack the count
    if not episodes:
        return f"{100 * rate:.1f}"
    return f"{100 * rate:.1f} {format_percent_interval(*wilson_interval(successes_of(rate, episodes), episodes))}"


def markdown_table(results: dict[str, dict[str, dict]]) -> str:
    """One line per run; ``distinct`` is the decision accuracy over distinct (image, query) pairs."""
    lines = ["| task | Table 1 row | success % [95% CI, Wilson] | decision accuracy % | distinct % | wall time (s) "
             "| env steps/s | labels |",
             "|---|---|---|---|---|---|---|---|"]
    for task, rows in results.items():
        for row, r in rows.items():
            sps = "-" if r.get("mean_sps") is None else f"{r['mean_sps']:.0f}"
            distinct = r.get("distinct_decision_accuracy")  # runs from before the metric have none
            lines.append(f"| {task} | {row} | {success_cell(r)} | {100 * r['decision_accuracy']:.2f} | "
                         f"{'-' if distinct is None else f'{100 * distinct:.2f}'} | "
                         f"{r.get('wall_time_s', float('nan')):.0f} | {sps} | {r['labels_spent']} |")
    return "\n".join(lines)


def plot(results: dict[str, dict[str, dict]], path: Path, seed: int | None = None) -> None:
    """Write :func:`table_figure` to ``path``."""
    fig = table_figure(results, seed)
    import matplotlib.pyplot as plt

    fig.savefig(path)
    plt.close(fig)


def table_figure(results: dict[str, dict[str, dict]], seed: int | None = None):
    """Horizontal bars per Table 1 row and task: success rate and decision accuracy (%), each bar
    labelled with its value. Every run here is one seed, and the title says so (``seed``: which)."""
    from training.plots import seeds_text  # first: it selects the headless backend

    import matplotlib.pyplot as plt
    import numpy as np

    tasks = list(results)
    rows = [r for r in ROWS if any(r in results[t] for t in tasks)]
    fig, axes = plt.subplots(1, 2, figsize=(12, 0.45 * len(rows) * len(tasks) + 1.8), dpi=110, sharey=True)
    y = np.arange(len(rows))
    height = 0.8 / len(tasks)
    for k, task in enumerate(tasks):
        for ax, key in zip(axes, ("success_rate", "decision_accuracy")):
            values = [100 * results[task][r][key] if r in results[task] else np.nan for r in rows]
            bars = ax.barh(y + k * height, values, height, label=task)
            ax.bar_label(bars, labels=["" if v != v else f"{v:.1f}" for v in values], padding=2, fontsize=7)
    episodes = sorted({int(r["eval_episodes"]) for t in tasks for r in results[t].values() if r.get("eval_episodes")})
    over = f", {'/'.join(map(str, episodes))} evaluation episodes" if episodes else ""
    for ax, what in zip(axes, ("greedy success rate", "decision accuracy vs the oracle")):
        ax.set_title(f"{what} (%)", fontsize=10)
        ax.set_xlabel(f"{what} (%)")
        ax.set_xlim(0, 112)  # room for the value labels of full bars
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(y + height * (len(tasks) - 1) / 2, rows)
    axes[0].invert_yaxis()
    axes[1].legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8, title="task")  # clear of the labels
    which = f" (seed {seed})" if seed is not None else ""
    fig.suptitle(f"Table 1 rows on {', '.join(tasks)}: {seeds_text([1])}{which} per run{over}", fontsize=11)
    fig.tight_layout()
    return fig


OPTION_GROUPS = [
    ("Runs", ("tasks", "rows", "seed", "profile")),
    ("PPO", ("value_loss", "normalize_rewards")),
    ("Runtime", ("threads",)),
    ("Output", ("out",)),
]


@click.command(cls=Command, option_groups=OPTION_GROUPS, renamed={"--task": "--env"},
               context_settings={"help_option_names": ["-h", "--help"]})
@version_option("python -m training.table")
@click.option("--env", "tasks", multiple=True, required=True, type=click.Choice(list(TASKS)),
              help="Built-in task (repeat it).")
@click.option("--row", "rows", multiple=True, type=click.Choice(list(ROWS)), help="Default: every row.")
@click.option("-o", "--out", type=click.Path(file_okay=False), default="runs/table1", show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@options.profile
@options.threads
@options.value_loss
@options.normalize_rewards
@json_option("every run's report ({task: {row: report}})")
@quiet_option
@reports_errors
def main(tasks, rows, out, seed, profile, threads, json_path, quiet, **ppo) -> None:
    """Run Table 1 rows and write OUT/table.md and OUT/table.png.

    \b
    Example:
      python -m training.table --env frozenlake-4x4 --env numberline --out runs/table1
    """
    out = Path(out)  # ppo: the TrainArgs-named PPO options (None = the profile's)
    results = {task: {row: run_row(task, row, out / task / slug(row), seed, profile, threads, progress=not quiet, **ppo)
                      for row in (rows or ROWS)} for task in tasks}
    table = markdown_table(results)
    (out / "table.md").write_text(table + "\n")
    plot(results, out / "table.png", seed)
    say = text_echo(json_path)  # --json: stdout holds the JSON alone
    say(table)
    say(f"wrote {out / 'table.md'} and {out / 'table.png'}")
    emit_json(json_path, results, say)


if __name__ == "__main__":
    main()
