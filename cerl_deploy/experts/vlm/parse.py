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
"""

from __future__ import annotations

import json
from dataclasses import dataclass

_DECODER = json.JSONDecoder()
_VERDICTS = {"true": True, "false": False}


class UnparseableAnswer(ValueError):
    """An answer from which no verdict can be read without guessing."""


@dataclass(frozen=True)
class Verdict:
    label: bool
    """True when the expert answers that the condition holds."""
    thought: str
    """The expert's reasoning (the ``"thought"`` field; empty when absent)."""


def json_objects(text: str) -> list[dict]:
    """Every top-level JSON object embedded in ``text`` (in order), skipping what is not JSON."""
    found, pos = [], 0
    while True:
        start = text.find("{", pos)
        if start < 0:
            return found
        try:
            value, end = _DECODER.raw_decode(text, start)
        except json.JSONDecodeError:
            pos = start + 1
            continue
        if isinstance(value, dict):
            found.append(value)
        pos = end


def _verdict(value: object) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.strip().lower() in _VERDICTS:
        return _VERDICTS[value.strip().lower()]
    raise UnparseableAnswer(f'"action" must be "True" or "False", got {json.dumps(value)[:60]}')


def _action(obj: dict) -> tuple[bool, object] | None:
    for key, value in obj.items():
        if isinstance(key, str) and key.strip().lower() == "action":
            return True, value
    return None


def parse_verdict(text: str | None) -> Verdict:
    """The verdict of an answer, or :class:`UnparseableAnswer` (see the module docstring)."""
    if not isinstance(text, str) or not text.strip():
        raise UnparseableAnswer("the answer is empty")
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
