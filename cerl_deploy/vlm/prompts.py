"""The paper's expert prompts ("Prompts for Expert Data Acquisition"), one per built-in task.

Each prompt is a template with three placeholders, filled by :func:`build_prompt`:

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

_JSON_REASONING = """Respond ONLY in the following JSON format:
```
{
  "thought": "<Step-by-step reasoning>",
  "action": "<True or False>"
}
```"""

_JSON_JUSTIFICATION = """Respond ONLY in the following JSON format:
```
{
  "thought": "<Step-by-step justification based on reasoning guidelines>",
  "action": "<True or False>"
}
```"""

_CONDITION = """Condition Under Evaluation:
'{condition}'
Your task is to determine whether this condition is TRUE or FALSE"""

NUMBERLINE = f"""Game: NumberLine-v0 – Visual Number Line Game (goal: reach the target position).

Observation:
- The screen displays a horizontal number line.
- The 'target position' and the 'current position' are indicated by labeled text rendered along this line.
- There is no direct access to the numeric positions—you must infer the current and target locations by reading the text in the image.

Game Context:
{{context}}

{_CONDITION} based on the current visual observation.

Previous Reasoning:
{{previous_thought}}

Reasoning Guidelines:
1. Read and interpret the labeled 'Target' and 'Current' positions shown on the number line.
2. Determine whether the current position is to the left or right of the target.
3. Use this understanding to evaluate whether the condition logically matches what is visible.
4. Only return 'True' if the image clearly supports the condition being evaluated.

{_JSON_REASONING}"""

BLACKJACK = f"""Game: Blackjack-v0 – Visual Blackjack Game (goal: get closer to 21 than the dealer).

Observation:
- The top part of the image shows the dealer's visible card.
- The bottom part shows the player's current hand.
- There is no numerical input. You must infer hand values from card visuals.
- Face cards (J, Q, K) count as 10.
- Ace can count as either 1 or 11.

Game Context:
{{context}}

{_CONDITION} in the current state.

Previous Reasoning:
{{previous_thought}}

Reasoning Guidelines:
1. Identify the dealer's visible card and assess its strength.
2. Visually estimate the player's hand value using the visible cards.
3. Evaluate whether the condition description logically matches the current visual state.
4. Only return 'True' if the visual evidence clearly supports the condition.

{_JSON_REASONING}"""

EZPOINTS = f"""Game: EZPoints-v0 – Card-Based Arithmetic Game (goal: evaluate to exactly 12).

Objective:
- Construct a valid arithmetic expression by selecting cards one at a time.
- Expressions must use visible cards (digits 1–10) and operators (+, *, =).
- Use '=' only if the formula is complete and expected to evaluate to 12.
- A maximum of 5 tokens can be selected (e.g., '4 + 8').

Game Rules:
- Number cards must match one of the visible cards and cannot repeat.
- Operators can only appear between valid numbers and must follow the formula logic.
- '=' is only valid if the formula includes at least two numbers and one operator.
- Face cards (J, Q, K) count as 10.

Rewards:
- +10 if '=' is selected and formula evaluates to exactly 12.
- -1 for invalid actions (e.g., repeated card, premature '=')
- 0 for valid intermediate steps.

Game Context:
{{context}}

{_CONDITION} in the current state.

Previous Reasoning:
{{previous_thought}}

Reasoning Guidelines:
1. Assess if the condition logically fits the current formula and visible cards.
2. Only return 'True' if the condition leads to a valid and useful next step.
3. Use visual and textual cues from the image (card layout, formula progress).

{_JSON_REASONING}"""

# The env's describe() is the paper's FrozenLake prompt from "Game:" down to its reasoning
# guidelines, with the episode's own map (the paper prints one fixed map; the tasks draw a new one).
FROZENLAKE = f"""{{context}}

Question: Based on the above, is the condition '{{condition}}' true?

{_JSON_JUSTIFICATION}"""

_BABYAI_HEAD = """Game: BabyAIText-v0 – Grid World with Language Instructions.

{context}

""" + _CONDITION + """ in the current state.

Reasoning Guidelines:
0. The agent is shaped like a triangle. The pointed tip of the triangle indicates the direction it is facing (e.g., North, South, East, West). 'Turn left' means rotating the triangle (agent) 90 degrees counterclockwise, and 'Turn right' means rotating it 90 degrees clockwise, relative to the direction the tip is pointing.
"""

_DIRECTIONS = """Directional terms like 'Left' and 'Right' are defined strictly relative to the agent's current facing direction. This means:
- If facing North, 'left' is West and 'right' is East.
- If facing East, 'left' is North and 'right' is South.
- If facing South, 'left' is East and 'right' is West.
- If facing West, 'left' is South and 'right' is North.
* Do not confuse these with object positions on the map or coordinates like (x, y). Always interpret directions from the agent's perspective."""

BABYAI_GOTO = _BABYAI_HEAD + f"""1. {_DIRECTIONS}
For example, if the agent is facing South and an object is at (x+1, y), that object is to the agent's left.
2. Explore the area if there are no target objects mentioned in the Scene Description.

{_JSON_REASONING}"""

BABYAI_PICKUP = _BABYAI_HEAD + f"""1. An object can only be picked up if it is in the cell directly in front of the agent.
2. Some objects, such as doors, cannot be picked up. Only items like keys, boxes, or balls are pickable.
3. {_DIRECTIONS}
4. Explore the area if there are no target objects mentioned in the Scene Description.

{_JSON_REASONING}"""

PROMPTS: dict[str, str] = {
    "numberline": NUMBERLINE,
    "blackjack": BLACKJACK,
    "ezpoints": EZPOINTS,
    "frozenlake-4x4": FROZENLAKE,
    "frozenlake-8x8": FROZENLAKE,
    "babyai-goto": BABYAI_GOTO,
    "babyai-pickup": BABYAI_PICKUP,
}
"""The seven task prompts, keyed by the task's CLI name."""

GENERIC = f"""You are the expert of an agent that acts in an environment from camera images.

Observation:
- The image shows the current state of the environment.

Context:
{{context}}

{_CONDITION} based on the image and the context.

{_JSON_REASONING}"""
"""The prompt of an own task (not one of the seven) that has no ``--vlm-prompt`` of its own."""

_PLACEHOLDER = re.compile(r"\{(" + "|".join(PLACEHOLDERS) + r")\}")


def uses_previous_thought(template: str) -> bool:
    return "{previous_thought}" in template


def task_template(task: str) -> str:
    """The paper's prompt for a built-in task (CLI name or gymnasium id); :data:`GENERIC` for an own
    task (any other name: a gymnasium id, an entry point, recorded frames)."""
    from cerl_deploy.envs import get_task, is_builtin  # the envs pull in gymnasium; only when asked

    if not is_builtin(task):
        return GENERIC

    name = get_task(task).name
    return PROMPTS[name]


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
