"""BehaviorTree.CPP v4 XML (what Groot2 opens and saves) to and from the tree JSON format.

The mapping, chosen so that BehaviorTree.CPP ticks a tree exactly as this project's py_trees
executor does (reactive composites, leaves that never return RUNNING):

| tree JSON | BehaviorTree.CPP v4 | why this node |
|---|---|---|
| ``selector`` / ``fallback`` | ``ReactiveFallback`` | re-ticks from the first child every tick, like py_trees ``memory=False`` |
| ``sequence`` | ``ReactiveSequence`` | the same |
| ``parallel`` (either policy) | ``ParallelAll max_failures="1"``, policy in ``_cerl_policy`` | ticks every child and fails if one fails, as py_trees does; ``Parallel`` stops at its thresholds |
| ``inverter`` | ``Inverter`` | |
| ``success_is_failure`` | ``ForceFailure`` | |
| ``failure_is_success`` | ``ForceSuccess`` | |
| ``condition`` | ``CerlCondition query="..."`` | one registered condition type; the query is its input port |
| ``action`` | ``CerlAction label="..."`` | one registered action type; the label is its input port |

Node names are the ``name`` attributes. ``<TreeNodesModel>`` declares the two leaf types and their
ports, so Groot2 shows and edits them. The two parallel policies tick identically here (see
:mod:`cerl_deploy.tree`), and BehaviorTree.CPP has no node for "success on one" that ticks every
child, so the policy travels in ``_cerl_policy``: BehaviorTree.CPP keeps attributes that start with
``_`` and are not its own as "other attributes" instead of refusing them as unknown ports.

Reading also accepts what a Groot2 user is likely to write for the same thing: ``Sequence`` and
``Fallback`` (identical to the reactive ones when no leaf returns RUNNING), the explicit forms
``<Condition ID="CerlCondition" .../>``, ``<Control ID=...>``, ``<Decorator ID=...>``, elements
without ``name`` (BehaviorTree.CPP then names them after their ID) and ``<SubTree ID=.../>``
without ports (inlined). Anything else is a :class:`TreeError` naming the file and the element,
e.g. ``/root/BehaviorTree[@ID='Main']/ReactiveFallback/SequenceWithMemory[2]``.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

from cerl_deploy.errors import TreeError
from cerl_deploy.tree import MAX_DEPTH, Node, TreeSpec

CONDITION_ID = "CerlCondition"
ACTION_ID = "CerlAction"
QUERY_PORT = "query"
LABEL_PORT = "label"
POLICY_ATTRIBUTE = "_cerl_policy"
# SubTrees are inlined, so a few of them nested can name exponentially many nodes: cap the result.
MAX_NODES = 100_000

_EXPORT = {
    "selector": "ReactiveFallback",
    "sequence": "ReactiveSequence",
    "parallel": "ParallelAll",
    "inverter": "Inverter",
    "success_is_failure": "ForceFailure",
    "failure_is_success": "ForceSuccess",
    "condition": CONDITION_ID,
    "action": ACTION_ID,
}
_IMPORT = {
    **{xml_id: kind for kind, xml_id in _EXPORT.items()},
    "Fallback": "selector",
    "Sequence": "sequence",
}
# Node types BehaviorTree.CPP knows that look close but tick differently: say why, not just "unknown".
_REFUSED = {
    "SequenceWithMemory": "it resumes at the failed child on the next tick; cerl trees re-tick from the first child",
    "Parallel": "it stops ticking children once its success/failure threshold is met; use ParallelAll max_failures=\"1\"",
    "ReactiveParallel": "it has no counterpart; use ParallelAll max_failures=\"1\"",
}
# The explicit form <Condition ID="..."/>: which node types each category tag may name.
_EXPLICIT_TAGS = {
    "Action": ("action",),
    "Condition": ("condition",),
    "Control": ("selector", "sequence", "parallel"),
    "Decorator": ("inverter", "success_is_failure", "failure_is_success"),
}
_LEAF_PORTS = {"condition": QUERY_PORT, "action": LABEL_PORT}
# XML 1.0 cannot carry these characters at all, not even as character references.
_NOT_XML = re.compile("[^\x09\x0a\x0d\x20-\ud7ff\ue000-\ufffd\U00010000-\U0010ffff]")

_MODEL = {
    "Condition": (CONDITION_ID, QUERY_PORT,
                  "The natural-language question about the image; SUCCESS when the classifier answers yes."),
    "Action": (ACTION_ID, LABEL_PORT, "The action label this leaf emits; it always returns SUCCESS."),
}


# --- JSON -> XML ---------------------------------------------------------------------------------
def to_xml(spec: TreeSpec, tree_id: str = "MainTree") -> str:
    """The tree as BehaviorTree.CPP v4 XML text; a value XML cannot carry is a :class:`TreeError`."""
    root = ET.Element("root", {"BTCPP_format": "4", "main_tree_to_execute": tree_id})
    tree = ET.SubElement(root, "BehaviorTree", {"ID": tree_id})
    tree.append(_element(spec, spec.root))
    model = ET.SubElement(root, "TreeNodesModel")
    for tag, (node_id, port, doc) in _MODEL.items():
        port_element = ET.SubElement(ET.SubElement(model, tag, {"ID": node_id}), "input_port",
                                     {"name": port, "type": "std::string"})
        port_element.text = doc
    ET.indent(root, space="  ")
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def _element(spec: TreeSpec, node: Node) -> ET.Element:
    attributes = {"name": _xml_value(spec, f"{node.path}.name", node.name)}
    if node.type in _LEAF_PORTS:
        function = _xml_value(spec, f"{node.path}.function", node.function or "")
        if len(function) >= 3 and function[0] == "{" and function[-1] == "}":
            # BehaviorTree.CPP reads a port value in braces as a blackboard key, not as text.
            raise TreeError(spec.source, f"{node.path}.function",
                            "a value in {braces} would be read by BehaviorTree.CPP as a blackboard key")
        attributes[_LEAF_PORTS[node.type]] = function
    elif node.type == "parallel":
        attributes["max_failures"] = "1"
        attributes[POLICY_ATTRIBUTE] = node.policy or "success_on_all"
    element = ET.Element(_EXPORT[node.type], attributes)
    element.extend([_element(spec, child) for child in node.children])
    return element


def _xml_value(spec: TreeSpec, path: str, value: str) -> str:
    bad = _NOT_XML.search(value)
    if bad:
        raise TreeError(spec.source, path, f"contains U+{ord(bad.group()):04X}, which XML 1.0 cannot carry")
    return value


# --- XML -> JSON ---------------------------------------------------------------------------------
def load_xml(path: str | Path) -> TreeSpec:
    """Parse a BehaviorTree.CPP v4 XML file into a validated :class:`TreeSpec`."""
    source = str(path)
    try:
        text = Path(path).read_bytes()
    except FileNotFoundError:
        raise TreeError(source, "", "no such file") from None
    except OSError as exc:
        raise TreeError(source, "", f"cannot read: {exc.strerror or exc}") from None
    return from_xml(text, source)


def from_xml(text: str | bytes, source: str = "<xml>") -> TreeSpec:
    """Parse XML text; every problem is a :class:`TreeError` naming the element path."""
    return TreeSpec.from_dict(xml_to_dict(text, source), source)


def xml_to_dict(text: str | bytes, source: str = "<xml>") -> dict[str, Any]:
    """The tree JSON (as a dict) of the main tree in ``text``."""
    try:
        # expat >= 2.4.1 (bundled with every supported Python) refuses entity-expansion bombs and
        # ElementTree never fetches external entities, so untrusted files are safe to parse.
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        line, column = exc.position
        raise TreeError(source, f"line {line} column {column + 1}", f"invalid XML: {_parse_message(exc)}") from None
    return _Reader(source).main(root)


def _parse_message(exc: ET.ParseError) -> str:
    return re.sub(r": line \d+, column \d+$", "", str(exc))


class _Reader:
    """Turns one BehaviorTree.CPP document into tree JSON, naming the element on every error."""

    def __init__(self, source: str):
        self.source = source
        self.trees: dict[str, tuple[ET.Element, str]] = {}
        self.nodes = 0

    def fail(self, path: str, message: str) -> TreeError:
        return TreeError(self.source, path, message)

    def main(self, root: ET.Element) -> dict[str, Any]:
        if root.tag != "root":
            raise self.fail(f"/{root.tag}", "expected <root BTCPP_format=\"4\"> as the document element")
        if root.get("BTCPP_format") != "4":
            raise self.fail("/root", f"BTCPP_format is {root.get('BTCPP_format')!r}; only version \"4\" is read")
        self._no_text(root, "/root")
        for child in root:
            if child.tag == "TreeNodesModel":
                continue  # declarations for Groot2; the mapping above fixes what each ID means
            path = self._child_path("/root", root, child)
            if child.tag != "BehaviorTree":
                raise self.fail(path, f"<{child.tag}> is not supported (expected BehaviorTree or TreeNodesModel)")
            tree_id = child.get("ID")
            if not tree_id:
                raise self.fail(path, "a BehaviorTree needs an ID")
            path = f"/root/BehaviorTree[@ID={_quote(tree_id)}]"
            if tree_id in self.trees:
                raise self.fail(path, "a second BehaviorTree with this ID")
            extra = sorted(set(child.attrib) - {"ID"})
            if extra:
                raise self.fail(path, f"attribute {extra[0]!r} is not supported on a BehaviorTree")
            self._no_text(child, path)
            if len(child) != 1:
                raise self.fail(path, f"a BehaviorTree needs exactly one root node, got {len(child)}")
            self.trees[tree_id] = (child[0], f"{path}/{child[0].tag}")
        if not self.trees:
            raise self.fail("/root", "no <BehaviorTree> in the document")
        main = root.get("main_tree_to_execute")
        if main is None:
            if len(self.trees) > 1:
                raise self.fail("/root", "several BehaviorTrees and no main_tree_to_execute")
            main = next(iter(self.trees))
        if main not in self.trees:
            raise self.fail("/root", f"main_tree_to_execute {main!r} names no BehaviorTree")
        element, path = self.trees[main]
        return self.node(element, path, depth=0, expanding=(main,))

    def node(self, element: ET.Element, path: str, depth: int, expanding: tuple[str, ...]) -> dict[str, Any]:
        if depth > MAX_DEPTH:
            raise self.fail(path, f"tree nested deeper than {MAX_DEPTH} levels")
        self._no_text(element, path)
        self.nodes += 1
        if self.nodes > MAX_NODES:
            raise self.fail(path, f"the tree has more than {MAX_NODES} nodes once SubTrees are inlined")
        if element.tag == "SubTree":
            return self.subtree(element, path, depth, expanding)
        attributes = dict(element.attrib)
        node_id = element.tag
        if element.tag in _EXPLICIT_TAGS:
            node_id = attributes.pop("ID", "")
            if not node_id:
                raise self.fail(path, f"<{element.tag}> needs an ID")
        if node_id in _REFUSED:
            raise self.fail(path, f"{node_id} cannot be mapped: {_REFUSED[node_id]}")
        kind = _IMPORT.get(node_id)
        if kind is None:
            supported = ", ".join(sorted(_IMPORT))
            raise self.fail(path, f"{node_id} has no counterpart in the cerl tree format (supported: {supported}, SubTree)")
        if element.tag in _EXPLICIT_TAGS and kind not in _EXPLICIT_TAGS[element.tag]:
            raise self.fail(path, f"{node_id} is not a{'n' if element.tag[0] in 'AE' else ''} {element.tag} node")
        # BehaviorTree.CPP names a node after its ID when the XML gives no name.
        name = attributes.pop("name", node_id)
        if not name.strip():
            raise self.fail(f"{path}/@name", "the name must not be empty")
        out: dict[str, Any] = {"type": kind, "name": name}
        if kind in _LEAF_PORTS:
            port = _LEAF_PORTS[kind]
            value = attributes.pop(port, None)
            if value is None or not value.strip():
                raise self.fail(path, f"a {node_id} needs a non-empty {port!r} attribute")
            out["function"] = value
        elif kind == "parallel":
            failures = attributes.pop("max_failures", None)
            if failures is None or failures.strip() != "1":
                raise self.fail(path, f"ParallelAll max_failures is {failures!r}; only \"1\" (fail when any child "
                                      "fails) matches a cerl parallel")
            out["policy"] = attributes.pop(POLICY_ATTRIBUTE, "success_on_all")
            if out["policy"] not in ("success_on_all", "success_on_one"):
                raise self.fail(f"{path}/@{POLICY_ATTRIBUTE}", f"unknown parallel policy {out['policy']!r}")
        if attributes:
            raise self.fail(f"{path}/@{sorted(attributes)[0]}", f"attribute not supported on {node_id}")
        children = [self.node(c, self._child_path(path, element, c), depth + 1, expanding) for c in element]
        if kind in _LEAF_PORTS:
            if children:
                raise self.fail(path, f"a {node_id} is a leaf and takes no children")
        elif kind in ("inverter", "success_is_failure", "failure_is_success"):
            if len(children) != 1:
                raise self.fail(path, f"a {node_id} decorator takes exactly one child, got {len(children)}")
            out["child"] = children[0]
        else:
            if not children:
                raise self.fail(path, f"a {node_id} needs at least one child")
            out["children"] = children
        return out

    def subtree(self, element: ET.Element, path: str, depth: int, expanding: tuple[str, ...]) -> dict[str, Any]:
        """Inline a port-free ``<SubTree ID=.../>`` (the JSON format has no subtrees)."""
        tree_id = element.get("ID", "")
        extra = sorted(set(element.attrib) - {"ID", "name"})
        if extra:
            raise self.fail(f"{path}/@{extra[0]}", "SubTree ports cannot be mapped (cerl trees have no blackboard)")
        if len(element):
            raise self.fail(path, "a SubTree takes no children")
        if tree_id not in self.trees:
            raise self.fail(path, f"SubTree ID {tree_id!r} names no BehaviorTree")
        if tree_id in expanding:
            raise self.fail(path, f"SubTree {tree_id!r} includes itself")
        inner, inner_path = self.trees[tree_id]
        return self.node(inner, inner_path, depth + 1, expanding + (tree_id,))

    def _no_text(self, element: ET.Element, path: str) -> None:
        texts = [element.text] + [c.tail for c in element]
        if any(t and t.strip() for t in texts):
            raise self.fail(path, "text content is not supported here")

    @staticmethod
    def _child_path(parent_path: str, parent: ET.Element, child: ET.Element) -> str:
        same = [c for c in parent if c.tag == child.tag]
        return f"{parent_path}/{child.tag}" + (f"[{same.index(child) + 1}]" if len(same) > 1 else "")


def _quote(value: str) -> str:
    return f"'{value}'" if "'" not in value else f'"{value}"'
