"""Strict JSON reading and text checks for files and answers that may be hostile.

Python's ``json`` accepts more than JSON and fails in ways the callers do not expect:

- ``NaN``, ``Infinity`` and ``-Infinity`` are accepted (they are not JSON), and ``1e999`` reads
  as ``inf``;
- an integer beyond the interpreter's int-string limit (4,300 digits) raises ``ValueError``, not
  ``JSONDecodeError``;
- 100,000 nested ``[`` raise ``RecursionError``, and a document nested a few hundred deep still
  parses but breaks any recursive code (``json.dumps``, ``repr``) that touches it later.

:func:`loads` turns all of these into :class:`json.JSONDecodeError`, so every caller's usual
one-line "not valid JSON" path covers them. :func:`text_problem` says why a string must not be
a name or a query (a lone surrogate cannot be encoded as UTF-8; control characters, line
separators and terminal escapes can forge lines on a terminal), and :func:`json_path_key` writes
an object key into a JSON path without letting it do either.
"""

from __future__ import annotations

import json
import math
import re
import unicodedata
from typing import Any, Callable, Iterator

MAX_DEPTH = 512
"""Nesting levels allowed (a tree's own limit, 256 levels of nodes, is two JSON levels per node)."""
MAX_INT_DIGITS = 4300
"""Digits of a JSON integer (Python's default int-string limit)."""

__all__ = ["MAX_DEPTH", "MAX_INT_DIGITS", "json_path_key", "jsonl_rows", "loads", "nesting_depth", "text_problem"]


def loads(text: str | bytes, *, max_depth: int = MAX_DEPTH, max_int_digits: int = MAX_INT_DIGITS,
          object_pairs_hook: Callable[[list[tuple[str, Any]]], Any] | None = None) -> Any:
    """``json.loads`` that accepts only JSON, bounded: every refusal is a ``json.JSONDecodeError``."""
    if isinstance(text, (bytes, bytearray)):
        text = bytes(text).decode("utf-8")  # UnicodeDecodeError: the callers' "not UTF-8" path

    def parse_int(digits: str) -> int:
        if len(digits.lstrip("-")) > max_int_digits:
            raise json.JSONDecodeError(f"an integer of {len(digits.lstrip('-'))} digits (at most "
                                       f"{max_int_digits})", text, max(0, text.find(digits)))
        return int(digits)

    def parse_float(literal: str) -> float:
        value = float(literal)
        if not math.isfinite(value):
            raise json.JSONDecodeError(f"the number {literal[:40]} is out of range", text, max(0, text.find(literal)))
        return value

    def parse_constant(name: str) -> float:
        raise json.JSONDecodeError(f"{name} is not JSON", text, max(0, text.find(name)))

    try:
        value = json.loads(text, parse_int=parse_int, parse_float=parse_float, parse_constant=parse_constant,
                           object_pairs_hook=object_pairs_hook)
    except RecursionError:
        raise json.JSONDecodeError(f"nested too deeply to parse (more than {max_depth} levels)", text, 0) from None
    except ValueError as exc:  # a JSONDecodeError itself, or int() refusing digits past the interpreter's limit
        if isinstance(exc, json.JSONDecodeError):
            raise
        raise json.JSONDecodeError(str(exc).splitlines()[0][:200], text, 0) from None
    if nesting_depth(value, max_depth) > max_depth:
        raise json.JSONDecodeError(f"nested more than {max_depth} levels deep", text, 0)
    return value


def jsonl_rows(text: str, source: Any) -> Iterator[tuple[int, Any]]:
    """``(line number, value)`` for every non-blank line of JSON Lines ``text`` read from ``source``;
    a line that is not JSON (:func:`loads`' rules) is a one-line error ``SOURCE:LINE: ...``."""
    from cerl_deploy.errors import CerlError

    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            yield number, loads(line)
        except json.JSONDecodeError as exc:
            raise CerlError(f"{source}:{number}: not a JSON row ({exc.msg})") from None


def nesting_depth(value: Any, stop: int | None = None) -> int:
    """Container levels of a parsed JSON value (``1`` for ``[]``, ``0`` for a number), counted
    without recursion; stops counting past ``stop``."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, dict):
            children = item.values()
        elif isinstance(item, list):
            children = item
        else:
            continue
        deepest = max(deepest, depth)
        if stop is not None and deepest > stop:
            return deepest
        stack.extend((child, depth + 1) for child in children if isinstance(child, (dict, list)))
    return deepest


_SURROGATE = re.compile("[\ud800-\udfff]")


def text_problem(text: str) -> str | None:
    """Why ``text`` cannot be a node name or a query, or None when it can: a lone surrogate (not
    encodable as UTF-8), or a control, line-separator or format character (newlines, terminal
    escapes such as ESC, C1 controls, bidirectional overrides) that could forge or hide
    terminal output."""
    match = _SURROGATE.search(text)
    if match:
        return f"holds a lone surrogate U+{ord(match.group()):04X} at character {match.start()} (not UTF-8 text)"
    for i, ch in enumerate(text):
        if unicodedata.category(ch) in ("Cc", "Cf", "Zl", "Zp", "Co", "Cn") and not _allowed_format(ch):
            return f"holds the control character U+{ord(ch):04X} at character {i}"
    return None


def _allowed_format(ch: str) -> bool:
    # zero-width joiners/non-joiners shape emoji and several scripts; they cannot move the cursor
    return ch in "\u200c\u200d"


def json_path_key(path: str, key: str) -> str:
    """``path.key`` for a plain key, else ``path["..."]`` with the key ASCII-escaped."""
    if key.isidentifier() and key.isascii():
        return f"{path}.{key}"
    return f"{path}[{json.dumps(key)}]"
