"""``cerl-sweep``: Table 1 rows x tasks x seeds on Ray Tune (``training.sweep`` does the work)."""

from __future__ import annotations

import click

from cerl_deploy.cli import Command, Interrupted, UserError, emit_json, json_option, quiet_option, reports_errors, text_echo, version_option
from cerl_deploy.tasks import TASKS
from training import options
from training.precision import PRECISIONS


OPTION_GROUPS = [
    ("Runs", ("tasks", "rows", "seeds", "profile", "budgets", "precision")),
    ("PPO", ("iterations", "rollout_steps", "num_envs", "minibatch_size", "num_minibatches", "normalize_rewards",
             "value_loss", "image_size", "image_encoder", "critic_warmup", "revisit_penalty")),
    ("Supervised", ("sup_epochs", "sup_class_weight", "sup_augment", "sup_patience_from", "bc_labels", "bc_explore",
                    "bc_unvisited", "dagger_beta0", "dagger_alpha", "dagger_quota", "dagger_repeats", "loop_labels",
                    "loop_episodes", "loop_share")),
    ("Evaluation", ("eval_interval", "eval_episodes")),
    ("Ray", ("address", "num_cpus", "cpus_per_trial", "gpus_per_trial")),
    ("Output", ("out",)),
]


@click.command(cls=Command, context_settings={"help_option_names": ["-h", "--help"]}, option_groups=OPTION_GROUPS,
               renamed={"--task": "--env"})  # one name for the task across the tools; --task until the next release
@version_option("cerl-sweep")
@click.option("--env", "tasks", multiple=True, required=True, type=click.Choice([*TASKS, "all"]),
              help="Built-in task (repeat it), or all.")
@click.option("--row", "rows", multiple=True,
              help="Table 1 row as training.table names it, its folder name, CERL, or all (default; repeat it).")
@click.option("--seed", "seeds", multiple=True, type=int, default=(0,), show_default=True, help="Repeat it.")
@click.option("-o", "--out", type=click.Path(file_okay=False), default="runs/sweep", show_default=True,
              help="Results folder: every run's folder, sweep.md, sweep.json, sweep.png, Tune's files.")
@click.option("--address", default=None,
              help="Join this Ray cluster (HOST:PORT or auto) instead of starting Ray here; see the docs.")
@click.option("--num-cpus", type=click.IntRange(min=1), default=None,
              help="Local Ray only: cores to use (default: all of this machine's).")
@click.option("--cpus-per-trial", type=click.FloatRange(min=0, min_open=True), default=1.0, show_default=True,
              help="Cores each trial reserves (and its torch threads).")
@click.option("--gpus-per-trial", type=click.FloatRange(min=0), default=0.0, show_default=True,
              help="GPUs each trial reserves.")
@options.profile
@options.rl_settings
@click.option("--budget", "budgets", multiple=True, type=click.IntRange(min=0),
              help="Expert labels per run (default: the profile's); repeat it for a curve against the budget, "
                   "each in OUT/<task>/<row>/budget<B>/seed<k>.")
@click.option("--rollout-steps", type=click.IntRange(min=1), default=None, help="Env steps per PPO iteration.")
@click.option("--eval-episodes", type=click.IntRange(min=1), default=None,
              help="Evaluation episodes (seeds 1,000,000 + i; the first 100 are the paper's; default: the profile's 100).")
@click.option("--sup-epochs", type=click.IntRange(min=1), default=None, help="Maximum supervised epochs.")
@options.supervised_settings
@click.option("--precision", type=click.Choice(PRECISIONS), default=None, help="Default: auto.")
@json_option("the summary")
@quiet_option
@reports_errors
def main(tasks, rows, seeds, budgets, out, address, num_cpus, cpus_per_trial, gpus_per_trial, profile, quiet,
         json_path, **settings) -> None:
    """Run Table 1 rows x tasks x seeds (x budgets) as Ray Tune trials; write OUT/sweep.md, sweep.json,
    sweep.png, and for several budgets budgets.png.

    A killed or failed sweep continues where it stopped when the same command is run again:
    finished runs are kept, started ones resume without buying their labels again.
    Exit codes: 0 done, 1 some trials failed (listed; the table covers the others), 2 bad input or no Ray,
    130 stopped (Ctrl-C, SIGTERM) before every trial finished.

    \b
    Examples:
      cerl-sweep --env numberline --row all --seed 0 --seed 1 --seed 2 --out runs/sweep
      cerl-sweep --env all --row CERL --seed 0 --seed 1 --cpus-per-trial 2 --out runs/sweep-cerl
      cerl-sweep --env babyai-goto --row CERL --budget 1000 --budget 3000 --budget 10000 --seed 0 --seed 1 --out runs/budgets
      cerl-sweep --address auto --env all --row all --seed 0 --out /shared/runs/table1   # a Ray cluster
    """
    from training.config import TrainArgs
    from training.sweep import RAY_MISSING, markdown, resolve_rows, sweep

    try:
        import ray.tune  # noqa: F401  (the [sweep] extra)
    except ImportError:
        raise UserError(RAY_MISSING) from None

    tasks = list(TASKS) if "all" in tasks else list(dict.fromkeys(tasks))
    overrides = {k: v for k, v in settings.items() if v is not None}  # the options are named after TrainArgs fields
    budgets = list(dict.fromkeys(budgets)) or [None]
    try:
        for task in tasks:  # cerl-train's own checks of the settings, before Ray starts
            for budget in budgets:
                TrainArgs(task=task, profile=profile, budget=budget, **overrides).resolved()
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    row_names = resolve_rows(rows)
    summary, failures = sweep(out, tasks, row_names, list(dict.fromkeys(seeds)), profile, budgets=budgets,
                              cpus_per_trial=cpus_per_trial, gpus_per_trial=gpus_per_trial, address=address,
                              num_cpus=num_cpus, verbose=0 if quiet else 1, **overrides)
    echo = text_echo(json_path)  # --json: stdout holds the JSON alone
    echo(markdown(summary))
    figures = (", sweep.png" if summary["runs"] else "") + (", budgets.png" if summary["budget_curves"] else "")
    echo(f"wrote {out}/sweep.md, sweep.json{figures}")
    emit_json(json_path, summary, echo)
    for line in failures:
        click.echo(f"failed: {line}", err=True)
    if summary["unfinished"]:
        raise Interrupted(f"stopped before {len(summary['unfinished'])} of the sweep's trials finished; "
                          f"run the same command again to continue them (finished runs are kept)")
    if failures:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
