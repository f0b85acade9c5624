"""``cerl-train``: train a condition classifier for a built-in task with CERL or a baseline."""

from __future__ import annotations

from pathlib import Path

import click

from cerl_deploy.extras import exit_unless_installed

exit_unless_installed("train", "cerl-train")  # one line, even for --help, before torch is imported below

from cerl_deploy.cli import (Command, Interrupted, check_output_folder, emit_json, interrupt_on_sigterm,  # noqa: E402
                             json_option, quiet_option, reports_errors, signal_name, text_echo, version_option)
from cerl_deploy.stats import format_percent_interval  # noqa: E402
from cerl_deploy.tasks import TASKS  # noqa: E402
from cerl_deploy.tasks.env_spec import env_options, pop_options, resolve_task  # noqa: E402
from cerl_deploy.experts import EXPERTS  # noqa: E402
from cerl_deploy.experts.vlm.options import noise_from_options, noise_options, pop_vlm_config, vlm_options  # noqa: E402
from training import options  # noqa: E402
from training.config import INITS, METHODS, TrainArgs  # noqa: E402
from training.precision import PRECISIONS  # noqa: E402
from training.rollout import VECTOR_ENVS  # noqa: E402


OPTION_GROUPS = [
    ("Task/env", ("env", "env_kwargs", "obs_key", "image_from", "action_map", "success_key", "oracle", "max_steps",
                  "frames_dir", "tree_path", "image_size", "image_encoder")),
    ("Method", ("method", "init", "er_coef", "seed", "profile")),
    ("Expert", ("expert", "expert_*", "budget")),
    ("VLM", ("vlm_*",)),
    ("PPO", ("iterations", "rollout_steps", "num_envs", "lr", "minibatch_size", "num_minibatches",
             "normalize_rewards", "value_loss", "target_kl", "entropy_coef", "critic_warmup", "revisit_penalty")),
    ("Supervised", ("sup_epochs", "sup_class_weight", "sup_augment", "sup_patience_from", "bc_labels", "bc_explore",
                    "bc_unvisited", "dagger_beta0", "dagger_alpha", "dagger_quota", "dagger_repeats", "loop_labels",
                    "loop_episodes", "loop_share")),
    ("Evaluation", ("eval_interval", "eval_episodes")),
    ("Stopping", ("stop_at_success", "stop_evals", "stop_patience")),
    ("Runtime", ("precision", "device", "threads", "vector_env", "env_workers")),
    ("Output", ("out", "tensorboard", "resume", "time_breakdown")),
]


@click.command(cls=Command, context_settings={"help_option_names": ["-h", "--help"]}, option_groups=OPTION_GROUPS,
               renamed={"--task": "--env"})  # one name for the task across the tools; --task until the next release
@version_option("cerl-train")
@click.option("--env", default=None, metavar="NAME",
              help=f"Task: a built-in one ({', '.join(TASKS)}), or an own env, a gymnasium id or module:Class "
                   "(needs --tree).")
@env_options
@click.option("--frames", "frames_dir", type=click.Path(file_okay=False), default=None,
              help="Train BC on the labelled frames of a cerl-label --out folder instead of an env.")
@click.option("--method", type=click.Choice(METHODS), default="cerl", show_default=True,
              help="cerl = rl_f with --init bc and --er-coef 0.1.")
@click.option("--init", type=click.Choice(INITS), default=None, help="Initialisation before RL (default: none; cerl: bc).")
@click.option("--er-coef", type=float, default=None, help="lambda_ER of expert regularization (default 0; cerl: 0.1).")
@click.option("--budget", type=click.IntRange(min=0), default=None, help="Expert labels to buy (default: the profile's).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("-o", "--out", type=click.Path(file_okay=False), required=True, help="Run folder.")
@click.option("--tree", "tree_path", type=click.Path(dir_okay=False), default=None,
              help="Behavior tree (default: the paper's tree for the task).")
@options.profile
@options.iterations
@click.option("--rollout-steps", type=click.IntRange(min=1), default=None, help="Env steps per PPO iteration.")
@options.num_envs
@options.image_size
@options.image_encoder
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), default=None, help="PPO learning rate.")
@options.minibatch_size
@options.minibatches
@options.normalize_rewards
@options.value_loss
@click.option("--target-kl", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Stop a PPO iteration's updates once approx-KL passes 1.5x this (default: never).")
@click.option("--entropy-coef", type=click.FloatRange(min=0), default=None,
              help="Weight of the PPO entropy bonus of the visited nodes (default: the profile's, Table 5's 0.05).")
@options.critic_warmup
@options.revisit_penalty
@options.eval_interval
@click.option("--eval-episodes", type=click.IntRange(min=1), default=None)
@click.option("--stop-at-success", type=click.FloatRange(0, 100), default=None, metavar="PCT",
              help="RL: stop once the evaluation success rate reaches PCT percent --stop-evals times in a row "
                   "(default: never).")
@click.option("--stop-evals", type=click.IntRange(min=1), default=None, metavar="K",
              help="Evaluations in a row at or above --stop-at-success needed to stop (default 1).")
@click.option("--stop-patience", type=click.IntRange(min=1), default=None, metavar="N",
              help="RL: stop after N evaluations without a new best model (default: never).")
@click.option("--sup-epochs", type=click.IntRange(min=1), default=None, help="Maximum supervised epochs.")
@options.supervised_settings
@click.option("--precision", type=click.Choice(PRECISIONS), default="auto", show_default=True)
@options.threads
@click.option("--device", default="auto", show_default=True, metavar="auto|cpu|cuda[:N]",
              help="torch device for training: auto = cuda when available, else cpu.")
@click.option("--vector-env", type=click.Choice(VECTOR_ENVS), default="sync", show_default=True,
              help="sync: the training envs step in this process; async: in worker processes (--env-workers; "
                   "default one per env, gymnasium's AsyncVectorEnv). Same results either way.")
@click.option("--env-workers", type=click.IntRange(min=1), default=None, metavar="N",
              help="Step the envs in N worker processes, each a group of them (implies --vector-env async).")
@click.option("--expert", type=click.Choice(EXPERTS), default="oracle", show_default=True,
              help="oracle: the env's ground truth; vlm: an OpenAI-compatible server (--vlm-base-url, --vlm-model).")
@noise_options
@vlm_options
@options.tensorboard
@click.option("--resume", is_flag=True, help="Continue the run in --out without buying labels again.")
@json_option("the final report")
@quiet_option
@click.option("--time-breakdown", is_flag=True,
              help="At the end, print the mean seconds per PPO iteration of each phase (the time/ metrics).")
@reports_errors
def main(tree_path, quiet, env, frames_dir, json_path, time_breakdown, **settings) -> None:
    """Buy expert labels, train, evaluate on the fixed evaluation episodes, write model.pt.

    \b
    Examples:
      cerl-train --env numberline --method cerl --out runs/numberline
      cerl-train --env frozenlake-4x4 --method bc --budget 500 --out runs/fl-bc --json
      cerl-train --env frozenlake-4x4 --iterations 5 --out runs/fl-time --time-breakdown
      cerl-train --env mypkg.envs:Courier --tree courier.json --out runs/courier
      cerl-train --frames frames/ --tree tree.json --out runs/frames   # BC on cerl-label's labels
    """
    settings["task"] = resolve_task(env, pop_options(settings), tree_path, frames_dir)
    check_output_folder(settings["out"], "--out")

    settings["vlm"] = pop_vlm_config(settings["expert"], settings)
    noise = noise_from_options(settings["expert"], settings["expert_noise"], settings.pop("expert_noise_query"))
    settings["expert_noise_query"] = tuple(noise.per_query.items())
    if frames_dir is not None:
        from training.frames import main_frames  # recorded frames: BC on cerl-label's labels, no env

        return main_frames(frames_dir, tree_path, quiet, settings, json_path)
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
    echo = text_echo(json_path)  # --json: stdout holds the JSON alone
    echo(format_report(report))
    if time_breakdown:
        from training.run_files import read_metrics
        from training.timing import breakdown_table

        echo(breakdown_table(read_metrics(Path(args.out) / "metrics.jsonl")))
    views = "metrics.csv, tensorboard/" if args.tensorboard and (Path(args.out) / "tensorboard").is_dir() else "metrics.csv"
    echo(f"wrote {args.out}/model.pt, metrics.jsonl, {views}, report.json, learning_curve.png")
    emit_json(json_path, report, echo)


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
        *_stop_lines(report),
    ])


def _stop_lines(report: dict) -> list[str]:
    if not report.get("stopped_early"):
        return []
    return [f"  stopped early        at iteration {report['stop_iteration']} ({report['stop_env_steps']:,} env steps): "
            f"{report['stop_reason']}"]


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
