"""``cerl-train``: train a condition classifier for a built-in task with CERL or a baseline."""

from __future__ import annotations

from pathlib import Path

import click

from cerl_deploy.extras import exit_unless_installed

exit_unless_installed("train", "cerl-train")  # one line, even for --help, before torch is imported below

from cerl_deploy.cli import (Command, Interrupted, check_output_folder, interrupt_on_sigterm, reports_errors,  # noqa: E402
                             signal_name, version_option)
from cerl_deploy.stats import format_percent_interval  # noqa: E402
from cerl_deploy.tasks import TASKS  # noqa: E402
from cerl_deploy.tasks.env_spec import env_options, pop_options, resolve_task  # noqa: E402
from cerl_deploy.experts import EXPERTS  # noqa: E402
from cerl_deploy.experts.vlm.options import noise_from_options, noise_options, pop_vlm_config, vlm_options  # noqa: E402
from training import options  # noqa: E402
from training.config import INITS, METHODS, TrainArgs  # noqa: E402
from training.precision import PRECISIONS  # noqa: E402


@click.command(cls=Command, context_settings={"help_option_names": ["-h", "--help"]})
@version_option("cerl-train")
@click.option("--task", default=None, type=click.Choice(list(TASKS)), help="Built-in task.")
@click.option("--env", default=None, help="An own env instead of --task: a gymnasium id or module:Class (needs --tree).")
@env_options
@click.option("--frames", "frames_dir", type=click.Path(file_okay=False), default=None,
              help="Train BC on the labelled frames of a cerl-label --out folder instead of an env.")
@click.option("--method", type=click.Choice(METHODS), default="cerl", show_default=True,
              help="cerl = rl_f with --init bc and --er-coef 0.1.")
@click.option("--init", type=click.Choice(INITS), default=None, help="Initialisation before RL (default: none; cerl: bc).")
@click.option("--er-coef", type=float, default=None, help="lambda_ER of expert regularization (default 0; cerl: 0.1).")
@click.option("--budget", type=click.IntRange(min=0), default=None, help="Expert labels to buy (default: the profile's).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Run folder.")
@click.option("--tree", "tree_path", type=click.Path(dir_okay=False), default=None,
              help="Behavior tree (default: the paper's tree for the task).")
@options.profile
@options.iterations
@click.option("--rollout-steps", type=click.IntRange(min=1), default=None, help="Env steps per PPO iteration.")
@options.num_envs
@options.image_size
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), default=None, help="PPO learning rate.")
@options.minibatch_size
@options.minibatches
@options.normalize_rewards
@options.value_loss
@click.option("--target-kl", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Stop a PPO iteration's updates once approx-KL passes 1.5x this (default: never).")
@options.eval_interval
@click.option("--eval-episodes", type=click.IntRange(min=1), default=None)
@click.option("--sup-epochs", type=click.IntRange(min=1), default=None, help="Maximum supervised epochs.")
@click.option("--precision", type=click.Choice(PRECISIONS), default="auto", show_default=True)
@options.threads
@click.option("--expert", type=click.Choice(EXPERTS), default="oracle", show_default=True,
              help="oracle: the env's ground truth; vlm: an OpenAI-compatible server (--vlm-base-url, --vlm-model).")
@noise_options
@vlm_options
@options.tensorboard
@click.option("--resume", is_flag=True, help="Continue the run in --out without buying labels again.")
@click.option("--quiet", is_flag=True, help="No progress bars.")
@click.option("--time-breakdown", is_flag=True,
              help="At the end, print the mean seconds per PPO iteration of each phase (the time/ metrics).")
@reports_errors
def main(tree_path, quiet, env, frames_dir, time_breakdown, **settings) -> None:
    """Buy expert labels, train, evaluate on the fixed evaluation episodes, write model.pt."""
    settings["task"] = resolve_task(settings["task"], env, pop_options(settings), tree_path, frames_dir)
    check_output_folder(settings["out"], "--out")

    settings["vlm"] = pop_vlm_config(settings["expert"], settings)
    noise = noise_from_options(settings["expert"], settings["expert_noise"], settings.pop("expert_noise_query"))
    settings["expert_noise_query"] = tuple(noise.per_query.items())
    if frames_dir is not None:
        from training.frames import main_frames  # recorded frames: BC on cerl-label's labels, no env

        return main_frames(frames_dir, tree_path, quiet, settings)
    from training.train import train  # torch loads here, after the arguments are checked

    try:
        args = TrainArgs(**settings)
        args.resolved()
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    try:
        with interrupt_on_sigterm():
            report = train(args, tree_path=tree_path, progress=not quiet)
    except KeyboardInterrupt as exc:  # everything bought is committed; train() closed the files on the way out
        raise Interrupted(f"{signal_name(exc)}: stopped; every label bought is kept in {args.out}/labels.sqlite "
                          f"(and the RL state of the last evaluation in state.pt): rerun with --resume to "
                          "continue") from None
    click.echo(format_report(report))
    if time_breakdown:
        from training.run_files import read_metrics
        from training.timing import breakdown_table

        click.echo(breakdown_table(read_metrics(Path(args.out) / "metrics.jsonl")))
    views = "metrics.csv, tensorboard/" if args.tensorboard and (Path(args.out) / "tensorboard").is_dir() else "metrics.csv"
    click.echo(f"wrote {args.out}/model.pt, metrics.jsonl, {views}, report.json, learning_curve.png")


def format_report(report: dict) -> str:
    return "\n".join([
        f"{report['method']} on {report['task']} (seed {report['seed']}, profile {report['profile']})",
        f"  success rate         {100 * report['success_rate']:6.2f} %   ({report['eval_episodes']} evaluation episodes"
        + (f"; 95% CI {format_percent_interval(*report['success_ci95'])}, Wilson)" if "success_ci95" in report else ")"),
        f"  decision accuracy    {100 * report['decision_accuracy']:6.2f} %   "
        f"({100 * report['distinct_decision_accuracy']:.2f} % of the distinct image-query pairs)",
        f"  inference / episode  {1e3 * report['inference_s_per_episode']:6.2f} ms",
        f"  parameters           {report['parameter_count']:,}" + _deployed(report),
        f"  labels spent         {report['labels_spent']}",
        *_usage_lines(report),
    ])


def _deployed(report: dict) -> str:
    deployed = report.get("deployed_parameter_count")
    if deployed is None:
        return ""
    return f"   ({deployed:,} deployed; the critic's {report['parameter_count'] - deployed:,} are training-only)"


def _usage_lines(report: dict) -> list[str]:
    usage = report.get("expert_usage")
    if not usage:
        return []
    return [
        f"  expert               {report.get('expert', '')}: {usage['answers']:,} answers, {usage['failures']} failed, "
        f"{usage['http_requests']:,} HTTP requests ({usage['http_retries']} retries, {usage['reasks']} re-asks)",
        f"  expert tokens        {usage['prompt_tokens']:,} prompt + {usage['completion_tokens']:,} completion",
        f"  expert cost          US${usage['cost_usd']:.4f}",
    ]


if __name__ == "__main__":
    main()
