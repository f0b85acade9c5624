"""GymCards' NumberLine: move a marker along the integers 0..5 until it sits on the target."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from PIL import Image, ImageDraw

from cerl_deploy.tasks import cards
from cerl_deploy.tasks.base import CerlEnv, oracle_query

MAX_POSITION = 5

# Number-line geometry at the native 300x300 (the line sits under the two text labels).
_LINE_Y = 235
_LINE_LEFT, _LINE_RIGHT = 30, 270
_TARGET_COLOR = (210, 40, 40)
_CURRENT_COLOR = (30, 90, 200)


def _tick_x(position: int) -> float:
    return _LINE_LEFT + position * (_LINE_RIGHT - _LINE_LEFT) / MAX_POSITION


class NumberLineEnv(CerlEnv):
    """
    ## Description

    GymCards' NumberLine (RL4VLM): a current position and a target position on the integers
    0..5. The agent steps left or right until the current position equals the target. The only
    way to know the positions is to read them off the image.

    ## Action Space

    `Discrete(2)`:

    | Num | Label        | Effect                                       |
    |-----|--------------|----------------------------------------------|
    | 0   | `MOVE_LEFT`  | position - 1 (stays at 0 when already at 0)  |
    | 1   | `MOVE_RIGHT` | position + 1 (stays at 5 when already at 5)  |

    ## Observation

    `Box(0, 255, (image_size, image_size, 3), uint8)`, drawn at 300x300 and resized: white
    background, the texts "Target: g" and "Current: p" in large type (as GymCards drew them),
    and below them a number line 0..5 with the target as a red ring and the current position as a
    blue dot. `info["text"]` states both positions in words.

    ## Rewards

    - +1 when the move reaches the target (the episode terminates);
    - -1 when the move does not shrink the distance to the target (moving away, or pushing
      against an end of the line);
    - 0 otherwise.

    ## Starting state

    Start and target are drawn uniformly from 0..5 with `self.np_random`; when they coincide the
    target becomes `(target + 1) % 5`, GymCards' own fix-up (so start != target always).

    ## Episode end

    - Termination: the current position equals the target.
    - Truncation: after `max_steps` steps (default 10 = GymCards' `2 * max_position`).

    ## Oracle

    | Query | True when |
    |---|---|
    | `Is current position less than target?` | `position < target` |
    | `Is current position greater than target?` | `position > target` |

    `is_success()`: `position == target`.
    """

    action_names = ("MOVE_LEFT", "MOVE_RIGHT")

    def __init__(self, image_size: int = 128, max_steps: int = 10, render_mode: str | None = "rgb_array"):
        super().__init__(image_size=image_size, max_steps=max_steps, render_mode=render_mode)
        self.position = 0
        self.target = 1

    # --- game ----------------------------------------------------------------------------------
    def _reset_game(self) -> None:
        self.position = int(self.np_random.integers(0, MAX_POSITION + 1))
        self.target = int(self.np_random.integers(0, MAX_POSITION + 1))
        if self.position == self.target:
            # GymCards' fix-up, kept for fidelity (it maps a clash onto 0..4, never onto 5).
            self.target = (self.target + 1) % MAX_POSITION

    def _step_game(self, action: int) -> tuple[float, bool]:
        before = abs(self.position - self.target)
        self.position = int(np.clip(self.position + (1 if action == 1 else -1), 0, MAX_POSITION))
        after = abs(self.position - self.target)
        if after == 0:
            return 1.0, True
        return (-1.0 if after >= before else 0.0), False

    # --- oracle --------------------------------------------------------------------------------
    @oracle_query("Is current position less than target?")
    def _is_left_of_target(self) -> bool:
        return self.position < self.target

    @oracle_query("Is current position greater than target?")
    def _is_right_of_target(self) -> bool:
        return self.position > self.target

    def is_success(self) -> bool:
        return self.position == self.target

    def describe(self) -> str:
        return (f"Number line from 0 to {MAX_POSITION}. Target: {self.target}. Current: {self.position}. "
                f"Goal: move the current position onto the target.")

    # --- drawing -------------------------------------------------------------------------------
    def _draw(self) -> np.ndarray:
        img = _number_line_background().copy()
        cards.paste_text(img, (24, 22), f"Target: {self.target}", 46, _TARGET_COLOR)
        cards.paste_text(img, (24, 100), f"Current: {self.position}", 46, _CURRENT_COLOR)
        draw = ImageDraw.Draw(img)
        tx, cx = _tick_x(self.target), _tick_x(self.position)
        draw.ellipse([tx - 17, _LINE_Y - 17, tx + 17, _LINE_Y + 17], outline=_TARGET_COLOR, width=5)
        draw.ellipse([cx - 10, _LINE_Y - 10, cx + 10, _LINE_Y + 10], fill=_CURRENT_COLOR)
        return np.array(img)


@lru_cache(maxsize=1)
def _number_line_background() -> Image.Image:
    """The static part of the frame: white canvas, the line, ticks and their numbers (cached;
    callers copy it)."""
    img = Image.new("RGB", (cards.CANVAS, cards.CANVAS), "white")
    draw = ImageDraw.Draw(img)
    draw.line([(_LINE_LEFT - 12, _LINE_Y), (_LINE_RIGHT + 12, _LINE_Y)], fill="black", width=4)
    label_font = cards.font(30)
    for p in range(MAX_POSITION + 1):
        x = _tick_x(p)
        draw.line([(x, _LINE_Y - 12), (x, _LINE_Y + 12)], fill="black", width=3)
        draw.text((x, _LINE_Y + 22), str(p), fill="black", font=label_font, anchor="mt")
    return img
