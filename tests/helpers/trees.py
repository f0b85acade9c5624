"""Where the example trees are, and small trees for tests built as dicts."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TREES = ROOT / "examples" / "trees"
TREE_FILES = sorted(TREES.glob("*.json"))


def cond(query, name=None):
    return {"type": "condition", "name": name or query, "function": query}


def act(label, name=None):
    return {"type": "action", "name": name or label, "function": label}


def node(kind, *children, name=None, **extra):
    return {"type": kind, "name": name or kind, "children": list(children), **extra}


def deco(kind, child, name=None):
    return {"type": kind, "name": name or kind, "child": child}
