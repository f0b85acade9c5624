"""The paper's expert prompts ("Prompts for Expert Data Acquisition"): filling and loading templates.

Each built-in task's prompt is a text file in its task folder (``cerl_deploy/tasks/<folder>/``,
named by the task's registry line, e.g. ``frozenlake/prompt.txt``). Each prompt is a template with three placeholders, filled by :func:`build_prompt`:

- ``{condition}``: the condition node's query, the paper's ``<node.function>``;
- ``{context}``: the env's text description of the state (``info["text"]``, ``env.describe()``);
- ``{previous_thought}``: the expert's reasoning at the previous question of the same episode
  (the paper's "Previous Reasoning" slot; NumberLine, BlackJack and EZPoints have it), ``none``
  at the first question.

The wording is the paper's. Where the paper's prompt holds the state itself (FrozenLake: the grid,
the agent's tile and the previous four actions; BabyAI-Text: mission, position, visible objects,
scene description, possible actions), the env's ``describe()`` writes exactly those lines, so
``{context}`` stands in for them. The three GymCards prompts (NumberLine, BlackJack, EZPoints) are
image-only in the paper; here they also carry the env's text under "Game Context", as the issue
asks for. A user template (``--vlm-prompt FILE``) uses the same placeholders.
"""

from __future__ import annotations

import re
from pathlib import Path

from cerl_deploy.errors import CerlError

PLACEHOLDERS = ("condition", "context", "previous_thought")
NO_PREVIOUS_THOUGHT = "none"

GENERIC = """You are the expert of an agent that acts in an environment from camera images.

Observation:
- The image shows the current state of the environment.

Context:
{context}

Question: Based on the image and the context, is the condition '{condition}' true?

Respond ONLY in the following JSON format:
```
{
  "thought": "<Step-by-step justification based on the image and the context>",
  "action": "<True or False>"
}
```"""
"""The prompt of an own task (not a built-in one) that has no ``--vlm-prompt`` of its own."""

_PLACEHOLDER = re.compile(r"\{(" + "|".join(PLACEHOLDERS) + r")\}")


def uses_previous_thought(template: str) -> bool:
    return "{previous_thought}" in template


def load_template(path: str | Path) -> str:
    """A user's prompt template: text with ``{condition}`` (required), ``{context}`` and
    ``{previous_thought}``; other braces are left alone."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise CerlError(f"{path}: cannot read the prompt template ({exc.strerror or exc})") from None
    check_template(text, str(path))
    return text


def check_template(template: str, source: str = "prompt template") -> None:
    if "{condition}" not in template:
        raise CerlError(f"{source}: a prompt template needs the placeholder {{condition}} (the query under evaluation)")


def build_prompt(template: str, condition: str, context: str = "", previous_thought: str | None = None) -> str:
    """Fill a template. Values are inserted once: braces inside them are never expanded."""
    values = {
        "condition": condition,
        "context": context.strip() or "(no text description)",
        "previous_thought": (previous_thought or "").strip() or NO_PREVIOUS_THOUGHT,
    }
    return _PLACEHOLDER.sub(lambda m: values[m.group(1)], template)
