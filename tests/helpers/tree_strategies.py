"""Random valid trees (hypothesis strategies) and every decision path of a tree, for tests."""

from __future__ import annotations

import re
from typing import Any, Iterator

from hypothesis import strategies as st

from cerl_deploy.safe_json import text_problem
from cerl_deploy.executor import Executor, Traversal
from cerl_deploy.tree import TreeSpec

# XML 1.0 cannot carry control characters other than tab, newline and carriage return.
_XML_CHAR = re.compile("[\x09\x0a\x0d\x20-\ud7ff\ue000-\ufffd\U00010000-\U0010ffff]")
# Tree text is printable (cerl_deploy.safe_json.text_problem: no control or format characters).
_chars = st.characters(codec="utf-8").filter(lambda c: _XML_CHAR.fullmatch(c) is not None and text_problem(c) is None)
# Mostly plain words, sometimes anything XML can carry (quotes, <, &, newlines, non-ASCII).
_text = st.one_of(
    st.sampled_from(["Root", "go", "Is the door open?", "a \"quoted\" <tag> & 'x'", "spaced  name", "ü"]),
    st.text(_chars, min_size=1, max_size=10),
).filter(lambda s: s.strip() != "")
# A small pool makes queries repeat, so trees ask the same question at several nodes.
_query = st.one_of(st.sampled_from(["q0?", "q1?", "q2?"]), _text).filter(
    lambda s: not (len(s) >= 3 and s[0] == "{" and s[-1] == "}"))


def _leaf() -> st.SearchStrategy[dict[str, Any]]:
    return st.one_of(
        st.builds(lambda n, f: {"type": "condition", "name": n, "function": f}, _text, _query),
        st.builds(lambda n, f: {"type": "action", "name": n, "function": f}, _text,
                  st.sampled_from(["LEFT", "RIGHT", "pick up"])),
    )


def _inner(children: st.SearchStrategy[dict[str, Any]]) -> st.SearchStrategy[dict[str, Any]]:
    many = st.lists(children, min_size=1, max_size=4)
    composite = st.builds(lambda t, n, c: {"type": t, "name": n, "children": c},
                          st.sampled_from(["selector", "fallback", "sequence"]), _text, many)
    parallel = st.builds(lambda n, c, p: {"type": "parallel", "name": n, "children": c, **p}, _text, many,
                         st.sampled_from([{}, {"policy": "success_on_all"}, {"policy": "success_on_one"}]))
    decorator = st.builds(lambda t, n, c, key: {"type": t, "name": n, key: c if key == "child" else [c]},
                          st.sampled_from(["inverter", "success_is_failure", "failure_is_success"]), _text,
                          children, st.sampled_from(["child", "children"]))
    return st.one_of(composite, parallel, decorator)


tree_dicts = st.recursive(_leaf(), _inner, max_leaves=12)
"""Valid trees as JSON dicts, of every node type and both decorator spellings (not necessarily one
action per tick)."""
trees = tree_dicts.map(TreeSpec.from_dict)
"""The same as :class:`TreeSpec` s."""


class _Unanswered(Exception):
    def __init__(self, query_id: int):
        self.query_id = query_id


def decision_paths(spec: TreeSpec) -> Iterator[tuple[dict[int, bool], Traversal]]:
    """Every distinct tick of ``spec``: the answers it reads (query id -> bool) and what py_trees did.

    A query gets one answer per tick, so a path branches only at a query not answered yet.
    """
    executor = Executor(spec)
    pending: list[dict[int, bool]] = [{}]
    while pending:
        answers = pending.pop()

        def decide(query_id: int) -> bool:
            if query_id not in answers:
                raise _Unanswered(query_id)
            return answers[query_id]

        try:
            traversal = executor.traverse(decide)
        except _Unanswered as missing:
            pending += [{**answers, missing.query_id: value} for value in (False, True)]
            executor = Executor(spec)  # the interrupted tick may have left py_trees state behind
            continue
        yield answers, traversal
