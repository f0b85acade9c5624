"""``cerl-check``: validate trees and prove that every tick ends at exactly one action."""

from __future__ import annotations

import sys

import click

from cerl_deploy.checker import check_tree, format_counterexample
from cerl_deploy.cli import Command, emit_json, json_option, reports_errors, text_echo, version_option
from cerl_deploy.extras import require
from cerl_deploy.tasks.env_spec import check_env_fits, env_options, pop_options, resolve_env
from cerl_deploy.tasks.registry import TASKS, get_task, is_builtin
from cerl_deploy.tree import TreeSpec


OPTION_GROUPS = [("Task/env", ("env_name", "env_kwargs", "obs_key", "image_from", "action_map", "success_key", "oracle",
                               "max_steps"))]


@click.command(cls=Command, context_settings={"help_option_names": ["-h", "--help"]}, option_groups=OPTION_GROUPS)
@version_option("cerl-check")
@click.argument("trees", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--env", "env_name", default=None, metavar="NAME",
              help=f"Also require that the env ({', '.join(TASKS)}, a gymnasium id or module:Class) has every "
                   "action label and its oracle every query.")
@env_options
@json_option("one result per tree")
@click.option("-q", "--quiet", is_flag=True, help="Print only the trees that fail.")
@reports_errors
def main(trees: tuple[str, ...], env_name: str | None, json_path: str | None, quiet: bool, **own_env) -> None:
    """Check behavior-tree JSON files.

    Exit codes: 0 all good, 1 a tree can tick into a dead end or two actions (a counterexample is
    printed) or does not fit --env, 2 a file that is not a valid tree.

    \b
    Examples:
      cerl-check examples/trees/*.json
      cerl-check examples/trees/numberline.json --env numberline
      cerl-check examples/trees/frozenlake.json --json | python -m json.tool
    """
    env_name = resolve_env(env_name, pop_options(own_env))
    if env_name is not None:
        require("tasks", f"cerl-check --env {env_name}")  # before any report: the env's classes need it
    echo = text_echo(json_path)  # stdout: the JSON alone
    results = []
    for path in trees:
        lines: list[str] = []
        results.append(_check_one(TreeSpec.load(path), env_name, lines.append))
        if not (quiet and results[-1]["ok"]):  # --quiet: only the trees that fail
            for line in lines:
                echo(line)
    emit_json(json_path, results, echo)
    sys.exit(0 if all(r["ok"] for r in results) else 1)


def _check_one(spec: TreeSpec, env_name: str | None, echo=click.echo) -> dict:
    """Check one tree, print what was found, and return it as plain data (for --json)."""
    report = check_tree(spec)
    echo(f"{spec.source}: {len(spec.nodes)} nodes, {len(spec.conditions)} conditions, "
         f"{len(spec.vocabulary)} distinct queries, {len(spec.action_nodes)} actions "
         f"({len(spec.actions)} distinct); {report.paths} decision paths, "
         f"at most {report.max_conditions_per_tick} conditions per tick")
    for node in report.unreachable:
        echo(f"  warning: unreachable {node.type} {node.name!r} at {node.path}")
    ok = report.ok
    problems = []
    if report.counterexample is not None:
        problems.append(report.counterexample.reason)
        echo(f"  FAIL: {report.counterexample.reason}")
        echo(format_counterexample(spec, report.counterexample))
    if env_name is not None:
        env_problems = _fits_env(spec, env_name, echo)
        problems += env_problems
        ok &= not env_problems
    if ok:
        echo("  ok: every tick ends at exactly one action" + (f"; fits {env_name}" if env_name else ""))
    return {"tree": spec.source, "tree_sha256": spec.sha256, "ok": ok, "nodes": len(spec.nodes),
            "conditions": len(spec.conditions), "queries": len(spec.vocabulary), "actions": len(spec.actions),
            "decision_paths": report.paths, "max_conditions_per_tick": report.max_conditions_per_tick,
            "unreachable": [node.path for node in report.unreachable], "env": env_name, "problems": problems}


def _fits_env(spec: TreeSpec, env_name: str, echo=click.echo) -> list[str]:
    """What does not fit between the tree and the env, one line each (printed as FAIL lines)."""
    if not is_builtin(env_name):  # an own env: made, reset, and its mapping and oracle tried
        problems = check_env_fits(spec, env_name)
        for line in problems:
            echo(f"  FAIL: {line}")
        return problems

    from gymnasium.envs.registration import load_env_creator

    env_cls = load_env_creator(get_task(env_name).entry_point)
    problems = []
    for node in spec.action_nodes:
        if node.function not in env_cls.action_names:
            problems.append(f"{node.path}.function: {env_name} has no action {node.function!r} "
                            f"(its actions: {', '.join(env_cls.action_names)})")
    for node in spec.conditions:
        if node.function not in env_cls.ORACLE:
            problems.append(f"{node.path}.function: {env_name}'s oracle cannot answer {node.function!r}")
    for line in problems:
        echo(f"  FAIL: {line}")
    return problems


if __name__ == "__main__":
    main()
