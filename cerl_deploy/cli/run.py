"""``cerl-run``: greedy episodes of a tree on a built-in environment, with latency profiling."""

from __future__ import annotations

import click

from cerl_deploy.cli import reports_errors, write_json
from cerl_deploy.envs import TASKS, make_env
from cerl_deploy.episodes import EVAL_SEED_BASE, OracleAnswerer, RunReport, run_episodes
from cerl_deploy.errors import CerlError
from cerl_deploy.profiling import format_latency_table
from cerl_deploy.tree import TreeSpec


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--tree", "tree_path", required=True, type=click.Path(dir_okay=False), help="Behavior tree JSON.")
@click.option("--env", "env_name", type=click.Choice(list(TASKS)), help="Built-in environment.")
@click.option("--expert", type=click.Choice(["oracle"]), default="oracle", show_default=True,
              help="Who answers the conditions: the env's ground-truth oracle.")
@click.option("--episodes", type=click.IntRange(min=1), default=100, show_default=True)
@click.option("--seed-base", type=int, default=EVAL_SEED_BASE, show_default=True,
              help="Episode i is reset with seed SEED_BASE + i (the fixed evaluation episodes).")
@click.option("--image-size", type=click.IntRange(min=8), default=128, show_default=True)
@click.option("--json", "json_path", type=click.Path(dir_okay=False), help="Also write the report as JSON.")
@reports_errors
def main(tree_path: str, env_name: str | None, expert: str, episodes: int, seed_base: int,
         image_size: int, json_path: str | None) -> None:
    """Run greedy episodes and report success, return, length and per-tick latency."""
    if env_name is None:
        raise CerlError("--env is required with --expert (the oracle lives in the environment)")
    spec = TreeSpec.load(tree_path)
    env = make_env(env_name, image_size=image_size)
    for label in spec.actions:
        env.action_index(label)  # fail before the first episode, naming the label
    for query in spec.vocabulary:
        if query not in env.ORACLE:
            raise CerlError(f"{tree_path}: {env_name}'s oracle cannot answer {query!r}")
    report = run_episodes(env, spec, OracleAnswerer(env, spec), episodes, seed_base)
    click.echo(f"{env_name} | tree {tree_path} | expert {expert} | {episodes} episodes "
               f"(seeds {seed_base}..{seed_base + episodes - 1})")
    click.echo(format_report(report))
    if json_path:
        write_json(json_path, {"env": env_name, "tree": tree_path, "tree_sha256": spec.sha256,
                               "expert": expert, "seed_base": seed_base, "image_size": image_size,
                               **report.to_dict()})
        click.echo(f"wrote {json_path}")


def format_report(report: RunReport) -> str:
    lines = [
        f"success rate       {100 * report.success_rate:7.2f} %",
        f"mean return        {report.mean_return:7.3f}",
        f"mean length        {report.mean_length:7.2f}",
        f"conditions / tick  {report.conditions_per_tick:7.2f}",
        "",
        format_latency_table(report.latency.summary()),
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
