"""``cerl-tree``: render a tree, convert it to and from BehaviorTree.CPP v4 XML, print its schema."""

from __future__ import annotations

import json
import re
from pathlib import Path

import click

from cerl_deploy.cli import Group, quiet_option, reports_errors, version_option, write_text
from cerl_deploy.tree import TreeSpec
from cerl_deploy.tree_render import FORMATS, parse_answers, render, tick_path
from cerl_deploy.tree_schema import tree_schema_text
from cerl_deploy.tree_xml import load_xml, to_xml

CONTEXT = {"help_option_names": ["-h", "--help"]}
RENAMED = {"--output": "--out"}  # one spelling across the tools (-o/--out); --output until the next release


def out_option(what: str):
    return click.option("-o", "--out", "output", type=click.Path(dir_okay=False), default=None,
                        help=f"{what} (default: standard output).")


@click.group(cls=Group, context_settings=CONTEXT)
@version_option("cerl-tree")
def main() -> None:
    """Render behavior trees and exchange them with BehaviorTree.CPP v4 / Groot2.

    \b
    Examples:
      cerl-tree render examples/trees/numberline.json
      cerl-tree render examples/trees/numberline.json --format mermaid \\
          --answers '{"Is current position less than target?": true}'
      cerl-tree to-xml examples/trees/frozenlake.json -o frozenlake.xml   # open it in Groot2
      cerl-tree from-xml frozenlake.xml -o frozenlake.json
      cerl-tree schema > tree.schema.json
    """


@main.command("render", context_settings=CONTEXT, renamed=RENAMED,
              option_groups=[("Picture", ("fmt", "answers")), ("Output", ("output",))])
@click.argument("tree", type=click.Path(dir_okay=False))
@click.option("--format", "fmt", type=click.Choice(FORMATS), default="ascii", show_default=True,
              help="ascii (py_trees' text tree), Graphviz dot, Mermaid flowchart, or svg (needs Graphviz).")
@click.option("--answers", metavar="JSON|FILE", default=None,
              help='Condition answers for one tick, marked on the picture: {"query text": true, ...} or a '
                   "list of booleans by query id; JSON text or a file.")
@out_option("The file to write")
@quiet_option
@reports_errors
def render_command(tree: str, fmt: str, answers: str | None, output: str | None, quiet: bool) -> None:
    """Print TREE (a tree JSON file) as a picture; with --answers, the path of that tick.

    \b
    Example:
      cerl-tree render examples/trees/numberline.json --answers '[false, true]' --format svg -o tick.svg
    """
    spec = TreeSpec.load(tree)
    path = tick_path(spec, parse_answers(spec, answers)) if answers is not None else None
    _emit(render(spec, fmt, path), output, quiet)


@main.command("to-xml", context_settings=CONTEXT, renamed=RENAMED,
              option_groups=[("Output", ("output", "tree_id"))])
@click.argument("tree", type=click.Path(dir_okay=False))
@out_option("The XML file to write")
@click.option("--tree-id", default=None,
              help="The BehaviorTree ID (default: the file name's stem, e.g. 'frozenlake').")
@quiet_option
@reports_errors
def to_xml_command(tree: str, output: str | None, tree_id: str | None, quiet: bool) -> None:
    """Convert TREE (JSON) to BehaviorTree.CPP v4 XML that Groot2 opens.

    Conditions become CerlCondition nodes with a 'query' port, actions CerlAction nodes with a
    'label' port, both declared in <TreeNodesModel>.

    \b
    Example:
      cerl-tree to-xml examples/trees/frozenlake.json -o frozenlake.xml
    """
    spec = TreeSpec.load(tree)
    _emit(to_xml(spec, tree_id or _tree_id(tree)), output, quiet)


@main.command("from-xml", context_settings=CONTEXT, renamed=RENAMED, option_groups=[("Output", ("output",))])
@click.argument("xml", type=click.Path(dir_okay=False))
@out_option("The tree JSON file to write")
@quiet_option
@reports_errors
def from_xml_command(xml: str, output: str | None, quiet: bool) -> None:
    """Convert a BehaviorTree.CPP v4 XML file (e.g. saved by Groot2) to tree JSON.

    \b
    Example:
      cerl-tree from-xml frozenlake.xml -o frozenlake.json
    """
    spec = load_xml(xml)
    _emit(json.dumps(spec.to_dict(), indent=2, ensure_ascii=False) + "\n", output, quiet)


@main.command("schema", context_settings=CONTEXT)
@reports_errors
def schema_command() -> None:
    """Print the JSON Schema (draft 2020-12) of the tree JSON format.

    \b
    Example:
      cerl-tree schema > tree.schema.json
    """
    click.echo(tree_schema_text(), nl=False)


def _emit(text: str, output: str | None, quiet: bool = False) -> None:
    if output is None:
        click.echo(text, nl=False)
    else:
        write_text(output, text)  # atomic: a failed run never leaves half a file
        if not quiet:
            click.echo(f"wrote {output}", err=True)


def _tree_id(path: str) -> str:
    """A BehaviorTree ID from a file name: letters, digits and '_' (Groot2 lists trees by ID)."""
    stem = re.sub(r"\W+", "_", Path(path).stem, flags=re.ASCII).strip("_")
    return stem if stem and not stem[0].isdigit() else f"Tree_{stem}" if stem else "MainTree"


if __name__ == "__main__":
    main()
