"""Reading the expert's verdict out of a chat answer: tolerant of wrapping, strict about the verdict.

The prompts ask for ``{"thought": "...", "action": "True" | "False"}``. Models wrap it in code
fences, put prose before or after it, or pretty-print it; :func:`parse_verdict` finds every JSON
object in the text that has an ``"action"`` field, wherever it sits. The verdict itself is strict:

- ``"action"`` must be ``"True"`` or ``"False"`` (any letter case, surrounding blanks ignored) or
  a JSON boolean; ``"Yes"``, ``"true-ish"``, ``"<True or False>"``, ``1`` are rejected;
- every object with an ``"action"`` must carry a valid verdict, and all must agree;
- no JSON object with an ``"action"`` at all is a rejection.

A rejection raises :class:`UnparseableAnswer` with the reason; the client then asks again (a
bounded number of times) and finally records a failure. It never guesses a label.

Hostile answers are rejections too, never another exception: an answer longer than
:data:`MAX_ANSWER_CHARS`, and JSON objects nested deeper than :data:`MAX_ANSWER_DEPTH`, holding
integers of more than :data:`MAX_INT_DIGITS` digits, ``NaN`` or ``Infinity`` are not read.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass

from cerl_deploy.safe_json import nesting_depth

MAX_ANSWER_CHARS = 64 << 10
"""Characters of one answer at most (a verdict with its reasoning is a few hundred)."""
MAX_FRAGMENTS = 256
"""Places that start like a JSON object but are not one, at most (each costs a decode attempt)."""
MAX_ANSWER_DEPTH = 32
MAX_INT_DIGITS = 100
_VERDICTS = {"true": True, "false": False}
_OBJECT_START = re.compile(r'\{\s*["}]')


def _bounded_int(digits: str) -> int:
    if len(digits) > MAX_INT_DIGITS:
        raise ValueError("integer too long")
    return int(digits)


def _finite_float(literal: str) -> float:
    value = float(literal)
    if not math.isfinite(value):
        raise ValueError("number out of range")
    return value


def _no_constant(name: str) -> float:
    raise ValueError(f"{name} is not JSON")


_DECODER = json.JSONDecoder(parse_int=_bounded_int, parse_float=_finite_float, parse_constant=_no_constant)


class UnparseableAnswer(ValueError):
    """An answer from which no verdict can be read without guessing."""


@dataclass(frozen=True)
class Verdict:
    label: bool
    """True when the expert answers that the condition holds."""
    thought: str
    """The expert's reasoning (the ``"thought"`` field; empty when absent)."""


def json_objects(text: str) -> list[dict]:
    """Every top-level JSON object embedded in ``text`` (in order), skipping what is not JSON.

    :class:`UnparseableAnswer` when the text is hostile: nested past the interpreter's stack, or
    more than :data:`MAX_FRAGMENTS` places that start like an object and are not one."""
    found, pos, failed = [], 0, 0
    while True:
        match = _OBJECT_START.search(text, pos)
        if match is None:
            return found
        start = match.start()
        try:
            value, end = _DECODER.raw_decode(text, start)
        except RecursionError:
            raise UnparseableAnswer("the answer holds JSON nested too deeply to read") from None
        except ValueError:  # JSONDecodeError, or a number the hooks refuse
            failed += 1
            if failed > MAX_FRAGMENTS:
                raise UnparseableAnswer(f"the answer holds more than {MAX_FRAGMENTS} fragments of broken JSON") from None
            pos = start + 1
            continue
        if isinstance(value, dict) and nesting_depth(value, MAX_ANSWER_DEPTH) <= MAX_ANSWER_DEPTH:
            found.append(value)
        pos = end


def _verdict(value: object) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.strip().lower() in _VERDICTS:
        return _VERDICTS[value.strip().lower()]
    shown = json.dumps(value)[:60] if nesting_depth(value) <= MAX_ANSWER_DEPTH else "a nested value"
    raise UnparseableAnswer(f'"action" must be "True" or "False", got {shown}')


def _action(obj: dict) -> tuple[bool, object] | None:
    for key, value in obj.items():
        if isinstance(key, str) and key.strip().lower() == "action":
            return True, value
    return None


def parse_verdict(text: str | None) -> Verdict:
    """The verdict of an answer, or :class:`UnparseableAnswer` (see the module docstring)."""
    if not isinstance(text, str) or not text.strip():
        raise UnparseableAnswer("the answer is empty")
    if len(text) > MAX_ANSWER_CHARS:
        raise UnparseableAnswer(f"the answer is {len(text):,} characters long (at most {MAX_ANSWER_CHARS:,})")
    candidates = [obj for obj in json_objects(text) if _action(obj) is not None]
    if not candidates:
        raise UnparseableAnswer('no JSON object with an "action" field in the answer')
    verdicts = [_verdict(_action(obj)[1]) for obj in candidates]
    if len(set(verdicts)) > 1:
        raise UnparseableAnswer(f"the answer holds {len(verdicts)} JSON verdicts that disagree")
    thought = next((v for k, v in candidates[-1].items() if isinstance(k, str) and k.strip().lower() == "thought"), "")
    if not isinstance(thought, str):
        thought = json.dumps(thought)
    return Verdict(verdicts[0], thought)
