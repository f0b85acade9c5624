"""Pictures of a tree, optionally with the path of one tick marked: ascii, Graphviz dot, Mermaid, svg.

Given condition answers, the tree is ticked once on the real :class:`~cerl_deploy.executor.Executor`
and the picture marks what that tick did: every condition it asked with its answer, the action it
reached, and the composites it went through; nodes it never reached stay plain.

ascii is py_trees' own ``ascii_tree`` (its symbols: ``[o]`` selector, ``[-]`` sequence, ``/_/``
parallel, ``-^-`` decorator, ``-->`` leaf; ``[o]``/``[x]`` success/failure after a tick). dot is
written here rather than taken from py_trees' ``dot_tree``, which uses node names as graph ids
(names need not be unique, and a ``:`` in one reads as a port); it keeps py_trees' shapes and
colours.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import textwrap
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import py_trees
from py_trees.common import Status

from cerl_deploy.errors import CerlError
from cerl_deploy.executor import Executor
from cerl_deploy.tree import Node, TreeSpec

FORMATS = ("ascii", "dot", "mermaid", "svg")


class RenderError(CerlError):
    """Answers that do not fit the tree, or a missing Graphviz for svg."""


@dataclass(frozen=True)
class TickPath:
    """What one tick did, by node id: the status of every node it ticked and the answers it read."""

    status: dict[int, Status] = field(default_factory=dict)
    answers: dict[int, bool] = field(default_factory=dict)  # condition node id -> answer
    actions: tuple[int, ...] = ()

    def summary(self, spec: TreeSpec) -> str:
        """One line: how many conditions the tick asked and which action it reached."""
        asked = f"{len(self.answers)} condition{'s' if len(self.answers) != 1 else ''} asked"
        if len(self.actions) == 1:
            node = spec.nodes[self.actions[0]]
            return f"tick: {asked}; action {node.function} ({node.name!r} at {node.path})"
        if not self.actions:
            return f"tick: {asked}; no action (not a valid tick)"
        return f"tick: {asked}; {len(self.actions)} actions (not a valid tick)"


# --- answers -------------------------------------------------------------------------------------
def parse_answers(spec: TreeSpec, raw: str, source: str = "--answers") -> dict[int, bool]:
    """Answers by query id, from JSON text or a JSON file: ``{"query text": true, ...}`` or a list of
    booleans indexed by query id (the order of ``spec.vocabulary``)."""
    text = raw
    if not raw.lstrip().startswith(("{", "[")):
        source = raw
        try:
            text = Path(raw).read_text(encoding="utf-8")
        except FileNotFoundError:
            raise RenderError(f"{source}: no such file (give a JSON object or list, or a file holding one)") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise RenderError(f"{source}: cannot read: {exc}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise RenderError(f"{source}: line {exc.lineno} column {exc.colno}: invalid JSON: {exc.msg}") from None
    return answers_from_json(spec, data, source)


def answers_from_json(spec: TreeSpec, data: Any, source: str = "--answers") -> dict[int, bool]:
    if isinstance(data, dict):
        out = {}
        for query, value in data.items():
            where = f"{source}: $[{json.dumps(query, ensure_ascii=False)}]"
            if query not in spec.vocabulary:
                raise RenderError(f"{where}: not a query of {spec.source}")
            out[spec.query_id(query)] = _boolean(value, where)
        return out
    if isinstance(data, list):
        if len(data) != len(spec.vocabulary):
            raise RenderError(f"{source}: $: {len(data)} answers for {len(spec.vocabulary)} queries "
                              f"(a list has one boolean per query id)")
        return {i: _boolean(v, f"{source}: $[{i}]") for i, v in enumerate(data)}
    raise RenderError(f"{source}: $: expected an object (query -> true/false) or a list of booleans")


def _boolean(value: Any, where: str) -> bool:
    if not isinstance(value, bool):
        raise RenderError(f"{where}: expected true or false, got {json.dumps(value)}")
    return value


def tick_path(spec: TreeSpec, answers: dict[int, bool]) -> TickPath:
    """Tick ``spec`` once with ``answers``; a query the tick asks but ``answers`` lacks is an error."""
    executor = Executor(spec)

    def decide(query_id: int) -> bool:
        if query_id not in answers:
            raise RenderError(f"--answers: no answer for query {query_id} "
                              f"{spec.vocabulary[query_id]!r}, which this tick asks")
        return answers[query_id]

    traversal = executor.traverse(decide)
    status = {node.id: b.status for node, b in _pairs(spec.root, executor.root) if b.status != Status.INVALID}
    return TickPath(status=status, answers={v.node_id: v.decision for v in traversal.visits},
                    actions=traversal.action_nodes)


def _pairs(node: Node, behaviour: py_trees.behaviour.Behaviour):
    """Each spec node with the py_trees behaviour the executor built for it (same shape)."""
    yield node, behaviour
    for child, child_behaviour in zip(node.children, behaviour.children):
        yield from _pairs(child, child_behaviour)


# --- formats -------------------------------------------------------------------------------------
def render(spec: TreeSpec, fmt: str, path: TickPath | None = None) -> str:
    """The tree in ``fmt`` (one of :data:`FORMATS`), with ``path`` marked when given."""
    if fmt == "ascii":
        return render_ascii(spec, path)
    if fmt == "dot":
        return render_dot(spec, path)
    if fmt == "mermaid":
        return render_mermaid(spec, path)
    if fmt == "svg":
        return render_svg(spec, path)
    raise ValueError(f"unknown format {fmt!r}")


def label(node: Node) -> str:
    """A node's name and what it holds: the query, the action label, the policy or decorator."""
    if node.type == "condition":
        return f"{node.name}: {node.function}"
    if node.type == "action":
        return f"{node.name} => {node.function}"
    if node.type == "parallel":
        return f"{node.name} ({node.policy})"
    if node.type in ("inverter", "success_is_failure", "failure_is_success"):
        return f"{node.name} ({node.type})"
    return node.name


def render_ascii(spec: TreeSpec, path: TickPath | None = None) -> str:
    executor = Executor(spec)
    visited = {}
    for node, behaviour in _pairs(spec.root, executor.root):
        behaviour.name = label(node)  # a throwaway executor: only the picture reads these names
        if path is not None and node.id in path.status:
            behaviour.status = path.status[node.id]
            visited[behaviour.id] = path.status[node.id]
            if node.id in path.answers:
                behaviour.feedback_message = "yes" if path.answers[node.id] else "no"
            elif node.id in path.actions:
                behaviour.feedback_message = "this tick's action"
    text = py_trees.display.ascii_tree(executor.root, visited=visited)
    return text + (path.summary(spec) + "\n" if path is not None else "")


# Shapes and fill colours of py_trees' dot_tree, so the pictures look alike.
_DOT_STYLE = {
    "selector": ("octagon", "cyan"),
    "sequence": ("box", "orange"),
    "parallel": ("parallelogram", "gold"),
    "inverter": ("ellipse", "ghostwhite"),
    "success_is_failure": ("ellipse", "ghostwhite"),
    "failure_is_success": ("ellipse", "ghostwhite"),
    "condition": ("ellipse", "gray"),
    "action": ("box", "gray"),
}
_YES, _NO, _ACTION, _PATH = "forestgreen", "firebrick", "palegreen", "blue"


def _dot_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"').replace("\r", "").replace("\n", "\\n") + '"'


def render_dot(spec: TreeSpec, path: TickPath | None = None) -> str:
    lines = [f"digraph {_dot_string(spec.root.name)} {{", "  graph [ordering=out];",
             '  node [fontname="times-roman", fontsize=9, style=filled];']
    for node in spec.nodes:
        shape, fill = _DOT_STYLE[node.type]
        attributes = {"label": _node_text(node, path), "shape": shape, "fillcolor": fill}
        if path is not None:
            if node.id in path.answers:
                attributes.update(color=_YES if path.answers[node.id] else _NO, penwidth="3")
            elif node.id in path.actions:
                attributes.update(fillcolor=_ACTION, color=_YES, penwidth="3")
            elif node.id in path.status:
                attributes.update(color=_PATH, penwidth="2")
            else:
                attributes.update(fontcolor="gray40", style="filled,dashed")
        lines.append(f"  n{node.id} [" + ", ".join(f"{k}={_dot_string(v)}" for k, v in attributes.items()) + "];")
    for node in spec.nodes:
        for child in node.children:
            on_path = path is not None and child.id in path.status
            lines.append(f"  n{node.id} -> n{child.id}" + (f' [color="{_PATH}", penwidth=2];' if on_path else ";"))
    lines.append("}")
    return "\n".join(lines) + "\n"


def _node_text(node: Node, path: TickPath | None) -> str:
    """A box's text: the name, then a long query wrapped, so pictures of real trees stay readable."""
    if node.type == "condition":
        text = node.name + ":\n" + "\n".join(textwrap.wrap(node.function or "", 40) or [""])
    else:
        text = label(node)
    if path is not None and node.id in path.answers:
        text = ("yes: " if path.answers[node.id] else "no: ") + text
    return text


def render_svg(spec: TreeSpec, path: TickPath | None = None) -> str:
    """The dot picture laid out by Graphviz's ``dot`` program."""
    dot = shutil.which("dot")
    if dot is None:
        raise RenderError("--format svg needs Graphviz's 'dot' program: install graphviz "
                          "(apt-get install graphviz, brew install graphviz or conda install graphviz)")
    done = subprocess.run([dot, "-Tsvg"], input=render_dot(spec, path), capture_output=True, text=True,
                          encoding="utf-8", check=False)
    if done.returncode != 0:
        message = (done.stderr.strip().splitlines() or ["no message"])[0]
        raise RenderError(f"Graphviz dot failed: {message}")
    return done.stdout


_MERMAID_SHAPES = {
    "selector": ("{{", "}}"),
    "sequence": ("[", "]"),
    "parallel": ("[/", "/]"),
    "inverter": ("([", "])"),
    "success_is_failure": ("([", "])"),
    "failure_is_success": ("([", "])"),
    "condition": ("(", ")"),
    "action": ("[[", "]]"),
}


def _mermaid_text(text: str) -> str:
    # Mermaid reads #name; as an entity code, so escape '#' first, then what a quoted label cannot hold.
    for plain, code in (("#", "#35;"), ('"', "#quot;"), ("<", "#lt;"), (">", "#gt;")):
        text = text.replace(plain, code)
    return '"' + text.replace("\r", "").replace("\n", "<br/>") + '"'


def render_mermaid(spec: TreeSpec, path: TickPath | None = None) -> str:
    lines = ["flowchart TD"]
    for node in spec.nodes:
        opening, closing = _MERMAID_SHAPES[node.type]
        lines.append(f"  n{node.id}{opening}{_mermaid_text(_node_text(node, path))}{closing}")
    edges = [(node.id, child.id) for node in spec.nodes for child in node.children]
    lines += [f"  n{parent} --> n{child}" for parent, child in edges]
    if path is not None:
        lines += ["  classDef yes stroke:#228b22,stroke-width:3px", "  classDef no stroke:#b22222,stroke-width:3px",
                  "  classDef action fill:#98fb98,stroke:#228b22,stroke-width:3px",
                  "  classDef ticked stroke:#0000ff,stroke-width:2px", "  classDef unvisited color:#666,stroke-dasharray:4"]
        for node in spec.nodes:
            if node.id in path.answers:
                kind = "yes" if path.answers[node.id] else "no"
            elif node.id in path.actions:
                kind = "action"
            else:
                kind = "ticked" if node.id in path.status else "unvisited"
            lines.append(f"  class n{node.id} {kind}")
        on_path = [str(i) for i, (_, child) in enumerate(edges) if child in path.status]
        if on_path:
            lines.append(f"  linkStyle {','.join(on_path)} stroke:#0000ff,stroke-width:2px")
    return "\n".join(lines) + "\n"
