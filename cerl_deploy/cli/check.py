"""``cerl-check``: validate trees and prove that every tick ends at exactly one action."""

from __future__ import annotations

import sys

import click

from cerl_deploy.checker import check_tree, format_counterexample
from cerl_deploy.cli import Command, reports_errors, version_option
from cerl_deploy.extras import require
from cerl_deploy.tasks.env_spec import check_env_fits, env_options, pop_options, resolve_env
from cerl_deploy.tasks.registry import TASKS, get_task, is_builtin
from cerl_deploy.tree import TreeSpec


@click.command(cls=Command, context_settings={"help_option_names": ["-h", "--help"]})
@version_option("cerl-check")
@click.argument("trees", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--env", "env_name", default=None, metavar="NAME",
              help=f"Also require that the env ({', '.join(TASKS)}, a gymnasium id or module:Class) has every "
                   "action label and its oracle every query.")
@env_options
@reports_errors
def main(trees: tuple[str, ...], env_name: str | None, **own_env) -> None:
    """Check behavior-tree JSON files.

    Exit codes: 0 all good, 1 a tree can tick into a dead end or two actions (a counterexample is
    printed) or does not fit --env, 2 a file that is not a valid tree.
    """
    env_name = resolve_env(env_name, pop_options(own_env))
    if env_name is not None:
        require("tasks", f"cerl-check --env {env_name}")  # before any report: the env's classes need it
    failed = False
    for path in trees:
        failed |= not _check_one(TreeSpec.load(path), env_name)
    sys.exit(1 if failed else 0)


def _check_one(spec: TreeSpec, env_name: str | None) -> bool:
    report = check_tree(spec)
    click.echo(f"{spec.source}: {len(spec.nodes)} nodes, {len(spec.conditions)} conditions, "
               f"{len(spec.vocabulary)} distinct queries, {len(spec.action_nodes)} actions "
               f"({len(spec.actions)} distinct); {report.paths} decision paths, "
               f"at most {report.max_conditions_per_tick} conditions per tick")
    for node in report.unreachable:
        click.echo(f"  warning: unreachable {node.type} {node.name!r} at {node.path}")
    ok = report.ok
    if report.counterexample is not None:
        click.echo(f"  FAIL: {report.counterexample.reason}")
        click.echo(format_counterexample(spec, report.counterexample))
    if env_name is not None:
        ok &= _fits_env(spec, env_name)
    if ok:
        click.echo("  ok: every tick ends at exactly one action" + (f"; fits {env_name}" if env_name else ""))
    return ok


def _fits_env(spec: TreeSpec, env_name: str) -> bool:
    if not is_builtin(env_name):  # an own env: made, reset, and its mapping and oracle tried
        problems = check_env_fits(spec, env_name)
        for line in problems:
            click.echo(f"  FAIL: {line}")
        return not problems

    from gymnasium.envs.registration import load_env_creator

    env_cls = load_env_creator(get_task(env_name).entry_point)
    ok = True
    for node in spec.action_nodes:
        if node.function not in env_cls.action_names:
            click.echo(f"  FAIL: {node.path}.function: {env_name} has no action {node.function!r} "
                       f"(its actions: {', '.join(env_cls.action_names)})")
            ok = False
    for node in spec.conditions:
        if node.function not in env_cls.ORACLE:
            click.echo(f"  FAIL: {node.path}.function: {env_name}'s oracle cannot answer {node.function!r}")
            ok = False
    return ok


if __name__ == "__main__":
    main()
