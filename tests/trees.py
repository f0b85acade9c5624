"""Small trees for tests, built as dicts."""


def cond(query, name=None):
    return {"type": "condition", "name": name or query, "function": query}


def act(label, name=None):
    return {"type": "action", "name": name or label, "function": label}


def node(kind, *children, name=None, **extra):
    return {"type": kind, "name": name or kind, "children": list(children), **extra}


def deco(kind, child, name=None):
    return {"type": kind, "name": name or kind, "child": child}
