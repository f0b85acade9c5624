"""Behavior trees in the paper's JSON format, parsed strictly into an immutable :class:`TreeSpec`.

The format (one object per node)::

    {"type": "selector", "name": "Root", "children": [
        {"type": "sequence", "name": "Move Right", "children": [
            {"type": "condition", "name": "Less", "function": "Is current position less than target?"},
            {"type": "action", "name": "Right", "function": "MOVE_RIGHT"}]},
        {"type": "action", "name": "Default", "function": "MOVE_LEFT"}]}

Node types and their keys (any other key is an error):

| type | keys | meaning |
|---|---|---|
| ``selector`` (alias ``fallback``) | ``children`` (non-empty) | first child that succeeds wins |
| ``sequence`` | ``children`` (non-empty) | fails at the first child that fails |
| ``parallel`` | ``children``, optional ``policy`` | ticks every child; ``success_on_all`` (default) or ``success_on_one`` |
| ``inverter``, ``success_is_failure``, ``failure_is_success`` | ``child`` (or ``children`` of one) | decorators |
| ``condition`` | ``function``: the natural-language query | succeeds when the query is answered true |
| ``action`` | ``function``: the action's label | succeeds and emits the action |

Every node also has ``type`` and a non-empty ``name`` (names need not be unique). Names, queries
and action labels are printable text: a lone surrogate (not UTF-8), a newline, a terminal escape
or any other control or format character is refused here, at parse time, so that nothing that
prints or serialises a tree later can crash or forge a line. The JSON itself is read strictly
(:mod:`cerl_deploy.safe_json`): ``NaN``/``Infinity``, integers past 4,300 digits and documents
nested past 512 levels are invalid JSON, reported like any other. Node ids are
preorder indices, so they are stable for a given file. The query vocabulary is the ordered list of
distinct condition strings (first appearance in preorder); a query's id is its index.

Note on ``parallel``: py_trees executes the tree, and with leaves that never return RUNNING its two
policies coincide (any failing child fails the parallel, otherwise it succeeds).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

from cerl_deploy.errors import TreeError
from cerl_deploy.safe_json import json_path_key, loads, text_problem

COMPOSITES = ("selector", "sequence", "parallel")
DECORATORS = ("inverter", "success_is_failure", "failure_is_success")
LEAVES = ("condition", "action")
ALIASES = {"fallback": "selector"}
NODE_TYPES = COMPOSITES + DECORATORS + LEAVES + tuple(ALIASES)
PARALLEL_POLICIES = ("success_on_all", "success_on_one")
MAX_DEPTH = 256

_KEYS = {
    **{t: {"type", "name", "children"} for t in ("selector", "sequence")},
    "parallel": {"type", "name", "children", "policy"},
    **{t: {"type", "name", "child", "children"} for t in DECORATORS},
    **{t: {"type", "name", "function"} for t in LEAVES},
}


@dataclass(frozen=True, eq=False)
class Node:
    """One validated node. ``function`` is the query (conditions) or the label (actions)."""

    id: int
    type: str
    name: str
    path: str
    function: str | None = None
    query_id: int | None = None
    policy: str | None = None
    children: tuple["Node", ...] = field(default=())

    def walk(self) -> Iterator["Node"]:
        """This node and its descendants in preorder (the order of ids)."""
        yield self
        for child in self.children:
            yield from child.walk()

    def to_dict(self) -> dict[str, Any]:
        """The node back in the JSON format (aliases resolved, decorators with ``child``)."""
        out: dict[str, Any] = {"type": self.type, "name": self.name}
        if self.type in LEAVES:
            out["function"] = self.function
        elif self.type in DECORATORS:
            out["child"] = self.children[0].to_dict()
        else:
            if self.policy is not None:
                out["policy"] = self.policy
            out["children"] = [c.to_dict() for c in self.children]
        return out


@dataclass(frozen=True, eq=False)
class TreeSpec:
    """A validated behavior tree: the root, all nodes by id, the query vocabulary and actions."""

    root: Node
    nodes: tuple[Node, ...]
    vocabulary: tuple[str, ...]
    source: str = "<tree>"

    # --- construction --------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path) -> "TreeSpec":
        """Parse and validate a tree file; every problem is a :class:`TreeError` naming the place."""
        source = str(path)
        try:
            text = Path(path).read_text(encoding="utf-8")
        except FileNotFoundError:
            raise TreeError(source, "", "no such file") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise TreeError(source, "", f"cannot read: {exc}") from None
        return cls.from_json(text, source)

    @classmethod
    def from_json(cls, text: str, source: str = "<tree>") -> "TreeSpec":
        try:
            # strict: 100k '[' (which exhaust json's stack), NaN, 5,000-digit integers are all
            # invalid JSON here, reported on the one-line path below
            data = loads(text, object_pairs_hook=_Object.from_pairs)
        except json.JSONDecodeError as exc:
            raise TreeError(source, f"line {exc.lineno} column {exc.colno}", f"invalid JSON: {exc.msg}") from None
        return cls.from_dict(data, source)

    @classmethod
    def from_dict(cls, data: Any, source: str = "<tree>") -> "TreeSpec":
        builder = _Builder(source)
        root = builder.node(data, "$", depth=0)
        return cls(root=root, nodes=tuple(root.walk()), vocabulary=tuple(builder.vocabulary), source=source)

    # --- views ---------------------------------------------------------------------------------
    @property
    def conditions(self) -> tuple[Node, ...]:
        return tuple(n for n in self.nodes if n.type == "condition")

    @property
    def action_nodes(self) -> tuple[Node, ...]:
        return tuple(n for n in self.nodes if n.type == "action")

    @property
    def actions(self) -> tuple[str, ...]:
        """Distinct action labels, in preorder of first appearance."""
        return tuple(dict.fromkeys(n.function for n in self.action_nodes))  # type: ignore[misc]

    def query_id(self, query: str) -> int:
        return self.vocabulary.index(query)

    def to_dict(self) -> dict[str, Any]:
        return self.root.to_dict()

    def canonical_json(self) -> str:
        """Whitespace- and key-order-independent text of the tree (what ``sha256`` hashes)."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"), ensure_ascii=False)

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.canonical_json().encode("utf-8")).hexdigest()


class _Object(dict):
    """A JSON object that remembers keys it saw twice (plain ``json`` keeps the last silently)."""

    duplicates: tuple[str, ...] = ()

    @classmethod
    def from_pairs(cls, pairs: list[tuple[str, Any]]) -> "_Object":
        obj = cls(pairs)
        if len(obj) != len(pairs):
            seen: set[str] = set()
            obj.duplicates = tuple(k for k, _ in pairs if k in seen or seen.add(k))  # type: ignore[func-returns-value]
        return obj


class _Builder:
    """Validates nodes depth-first, assigning preorder ids and query ids as it goes."""

    def __init__(self, source: str):
        self.source = source
        self.next_id = 0
        self.vocabulary: dict[str, int] = {}

    def fail(self, path: str, message: str) -> TreeError:
        return TreeError(self.source, path, message)

    def check_text(self, text: str, path: str, what: str) -> None:
        problem = text_problem(text)
        if problem:
            raise self.fail(path, f"{what} {problem}")

    def node(self, data: Any, path: str, depth: int) -> Node:
        if depth > MAX_DEPTH:
            raise self.fail(path, f"tree nested deeper than {MAX_DEPTH} levels")
        if not isinstance(data, dict):
            raise self.fail(path, f"expected a node (JSON object), got {_json_kind(data)}")
        if getattr(data, "duplicates", ()):
            raise self.fail(json_path_key(path, data.duplicates[0]), "duplicate key")
        if "type" not in data:
            raise self.fail(path, "missing 'type'")
        raw_type = data["type"]
        if not isinstance(raw_type, str) or raw_type not in NODE_TYPES:
            raise self.fail(f"{path}.type", f"unknown node type {_shown(raw_type)}; expected one of {', '.join(NODE_TYPES)}")
        kind = ALIASES.get(raw_type, raw_type)
        unknown = sorted(set(data) - _KEYS[kind])
        if unknown:
            allowed = ", ".join(sorted(_KEYS[kind]))
            raise self.fail(json_path_key(path, unknown[0]), f"unknown key for a {raw_type} node (allowed: {allowed})")
        name = data.get("name")
        if not isinstance(name, str) or not name.strip():
            raise self.fail(f"{path}.name" if "name" in data else path,
                            "missing 'name'" if "name" not in data else "'name' must be a non-empty string")
        self.check_text(name, f"{path}.name", "'name'")
        node_id = self.next_id
        self.next_id += 1
        if kind in LEAVES:
            return self.leaf(data, path, node_id, kind, name)
        children = self.children(data, path, kind, raw_type, depth)
        policy = None
        if kind == "parallel":
            policy = data.get("policy", "success_on_all")
            if policy not in PARALLEL_POLICIES:
                raise self.fail(f"{path}.policy", f"unknown parallel policy {_shown(policy)}; expected one of {', '.join(PARALLEL_POLICIES)}")
        return Node(id=node_id, type=kind, name=name, path=path, policy=policy, children=children)

    def leaf(self, data: dict, path: str, node_id: int, kind: str, name: str) -> Node:
        what = "query" if kind == "condition" else "action label"
        if "function" not in data:
            raise self.fail(path, f"missing 'function' (the {kind}'s {what})")
        function = data["function"]
        if not isinstance(function, str) or not function.strip():
            raise self.fail(f"{path}.function", f"the {kind}'s {what} must be a non-empty string")
        self.check_text(function, f"{path}.function", f"the {kind}'s {what}")
        query_id = None
        if kind == "condition":
            query_id = self.vocabulary.setdefault(function, len(self.vocabulary))
        return Node(id=node_id, type=kind, name=name, path=path, function=function, query_id=query_id)

    def children(self, data: dict, path: str, kind: str, raw_type: str, depth: int) -> tuple[Node, ...]:
        if kind in DECORATORS:
            if "child" in data and "children" in data:
                raise self.fail(path, f"a {raw_type} decorator takes 'child' or 'children', not both")
            if "child" in data:
                return (self.node(data["child"], f"{path}.child", depth + 1),)
        if "children" not in data:
            raise self.fail(path, f"missing {'child' if kind in DECORATORS else 'children'}")
        raw = data["children"]
        if not isinstance(raw, list):
            raise self.fail(f"{path}.children", f"expected a list of nodes, got {_json_kind(raw)}")
        if not raw:
            raise self.fail(f"{path}.children", f"a {raw_type} needs at least one child")
        if kind in DECORATORS and len(raw) != 1:
            raise self.fail(f"{path}.children", f"a {raw_type} decorator takes exactly one child, got {len(raw)}")
        return tuple(self.node(c, f"{path}.children[{i}]", depth + 1) for i, c in enumerate(raw))


def _shown(value: Any) -> str:
    """A value for an error line: its repr (which escapes what is not printable), cut short."""
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _json_kind(value: Any) -> str:
    if isinstance(value, dict):
        return "an object"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, bool):
        return "a boolean"
    if value is None:
        return "null"
    return "a number"
