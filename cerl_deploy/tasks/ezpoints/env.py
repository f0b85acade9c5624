"""GymCards' EZPoints: build a formula from two cards and '+'/'*' that evaluates to 12."""

from __future__ import annotations

import ast
import operator
from functools import lru_cache

import numpy as np
from PIL import Image, ImageDraw

from cerl_deploy.tasks import cards
from cerl_deploy.tasks.base import CerlEnv, oracle_query
from cerl_deploy.errors import CerlError

TARGET = 12
NUMBERS = tuple(range(1, 11))
OPERATORS = ("+", "*")
MAX_TOKENS = 5  # a step taken with more tokens than this is refused (GymCards' length limit)
BLANK = " "  # GymCards' token for a refused number: it makes the formula grow, so episodes end
INVALID_PICKS = ("blank", "skip")  # what a number with no unused card does (see the docstring)
_DIVISORS = (1, 2, 3, 4, 6)  # values v for which a second card 12 // v makes 12 by '*'

# Layout at the native 300x300: two big cards on top, the formula below them.
_CARD_W, _CARD_H = 128, 180
_CARD_Y = 10
_CARD_XS = (14, 158)
_LABEL_Y, _FORMULA_Y = 200, 240


def _evaluate(formula: list[str]) -> int | None:
    """The formula's value as GymCards computed it, ``eval("".join(formula))``, or ``None`` where
    that raised (e.g. ``3 +`` or ``* 4``).

    Only integer literals, binary ``+``, ``*`` and ``**`` (two '*' in a row) and unary ``+`` can
    come out of the tokens, so the expression is walked with exactly those and never ``eval``-ed.
    Blank tokens are whitespace to the parser ("3", " ", "+" reads "3 +", but "3", " ", "4" does
    not parse); leading ones are stripped first because ``eval`` strips them and ``ast.parse``
    would call them an indent.
    """
    try:
        tree = ast.parse("".join(formula).lstrip(" \t"), mode="eval")
    except SyntaxError:
        return None
    return _walk(tree.body)


_BINOPS = {ast.Add: operator.add, ast.Mult: operator.mul, ast.Pow: operator.pow}


def _walk(node: ast.AST) -> int | None:
    if isinstance(node, ast.Constant) and type(node.value) is int:
        return node.value
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.UAdd):
        return _walk(node.operand)
    if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
        left, right = _walk(node.left), _walk(node.right)
        if left is None or right is None:
            return None
        return _BINOPS[type(node.op)](left, right)
    return None


def _is_number(token: str) -> bool:
    return token.isdigit()


def _unused_value_query(k: int):
    """The oracle predicate of "Is 'k' visible in cards and not in the formula?"."""

    def predicate(env: "EZPointsEnv") -> bool:
        return env._card_unused(k)

    predicate.__name__ = f"_value_{k}_unused"
    return oracle_query(f"Is '{k}' visible in cards and not in the formula?")(predicate)


class EZPointsEnv(CerlEnv):
    """
    ## Description

    GymCards' EZPoints (RL4VLM), an easy "24 game": two cards are shown and the agent writes a
    formula with their values and '+' or '*', one token per step, then submits it with '='. The
    cards always admit a solution: the first card has rank 2..13 (value `min(rank, 10)`, J/Q/K
    count 10); the second card's value is `12 // v` when `v` is in {1, 2, 3, 4, 6} and a fair coin
    says so, else `12 - v` (a ten-valued second card always shows a 10, as GymCards' `T`); then
    the two cards are swapped with probability 1/2. Suits are drawn with `self.np_random` too.
    The rules follow GymCards' `gym-cards/gym_cards/envs/ezpoints.py` (RL4VLM commit b989b57),
    checked step for step against a port of it in `tests/envs/test_ezpoints_gymcards.py`.

    ## Action Space

    `Discrete(13)`:

    | Num  | Label          | Effect                                                  |
    |------|----------------|---------------------------------------------------------|
    | 0..9 | `1` .. `10`    | append that number if an unused card has that value, else a blank |
    | 10   | `+`            | append '+'                                              |
    | 11   | `*`            | append '*'                                              |
    | 12   | `=`            | submit the formula (ends the episode)                   |

    GymCards' rules, followed here: operators are never checked, so '+'/'*' at the start, after
    another operator, or twice in a row are appended; a number right after a number is appended
    too (valid while an unused card has that value), and the tokens are concatenated when
    evaluated ("3", "9" reads 39). '=' is accepted at any time.

    ## Observation

    `Box(0, 255, (image_size, image_size, 3), uint8)`, drawn at 300x300 on a green table: the two
    cards on top, "Formula:" and the tokens so far below them. `info["text"]` lists the cards with
    their values and the formula.

    ## Rewards

    - a number with no unused card of that value: -1 and the episode goes on. With
      `invalid_pick="blank"` (the default, GymCards') a blank token `" "` is appended, "to make sure
      the formula length increases": it counts towards the length limit, shows as extra space in
      the frame and reads as whitespace when the formula is evaluated (so "3", " ", "4" does not
      parse). With `invalid_pick="skip"` (this project's rule before it followed GymCards) nothing
      is appended, so invalid picks alone never end an episode and `max_steps` does;
    - '=': +10 when both cards are used and the formula evaluates to 12, else -1 (terminates).
      The value is what GymCards' `eval` of the joined tokens gives (so `+ 3 * 4` counts; a
      formula that does not parse, such as `3 +`, scores -1);
    - a step taken when the formula already holds more than 5 tokens: -1 and the episode is
      truncated (GymCards' length limit; the action is ignored);
    - 0 otherwise.

    ## Starting state

    Two cards as described above; an empty formula.

    ## Episode end

    - Termination: '='.
    - Truncation: a step taken with more than 5 tokens in the formula, or `max_steps` steps
      (default 20). Every step appends a token or ends the episode, so with blanks an episode
      ends by its 7th step and `max_steps` is only the safety net of `invalid_pick="skip"`.

    ## Oracle

    `formula` is the list of tokens so far, blanks included; the *shown* tokens are the others
    (what the frame lets one read). A card is unused when the formula has fewer numbers of its
    value than there are cards of that value. The queries about the formula's shape read the shown
    tokens; the token-limit query counts every token, blanks too, as GymCards' limit does.

    | Query | True when |
    |---|---|
    | `Is the formula complete and does it evaluate to 12?` | shown tokens are `number op number` and the formula equals 12 |
    | `Does the formula end with a number and not yet have an operator?` | last shown token is a number and none is '+' or '*' |
    | `Is '+' a better choice based on remaining values?` | the two card values sum to 12 |
    | `Is the formula empty or ends with an operator?` | no shown token, or the last one is '+' or '*' |
    | `Is 'k' visible in cards and not in the formula?` (k = 1..10) | an unused card has value k |
    | `Is the formula at 5 tokens and not yet evaluated?` | formula has at least 5 tokens, blanks included |

    (`number op number` uses both cards: numbers can only come from unused cards. Blanks between
    such tokens are whitespace to the evaluation, so the first query is exactly "'=' scores now".)

    `is_success()`: the episode ended with '=' on a formula that scored +10.
    """

    action_names = tuple(str(n) for n in NUMBERS) + OPERATORS + ("=",)

    def __init__(self, image_size: int = 128, max_steps: int = 20, render_mode: str | None = "rgb_array",
                 invalid_pick: str = "blank"):
        if invalid_pick not in INVALID_PICKS:
            raise CerlError(f"EZPoints invalid_pick must be one of {INVALID_PICKS}, got {invalid_pick!r}")
        super().__init__(image_size=image_size, max_steps=max_steps, render_mode=render_mode)
        self.invalid_pick = invalid_pick
        self.cards: list[cards.Card] = []
        self.formula: list[str] = []
        self.solved = False
        self._overlong = False

    # --- game ----------------------------------------------------------------------------------
    def _reset_game(self) -> None:
        self.cards = self._generate_cards()
        self.formula = []
        self.solved = False
        self._overlong = False

    def _generate_cards(self) -> list[cards.Card]:
        """GymCards' generator, in its order of random draws, with ``self.np_random``."""
        rank = int(self.np_random.integers(2, 14))
        first = cards.Card(min(rank, 10), {11: "J", 12: "Q", 13: "K"}.get(rank, str(rank)),
                           cards.SUITS[int(self.np_random.integers(len(cards.SUITS)))])
        v = first.value
        if v in _DIVISORS and self.np_random.random() <= 0.5:
            second_value = TARGET // v
        else:
            second_value = TARGET - v
        # GymCards names the second card by its value alone: a ten-valued one is always a 'T'.
        second = cards.Card(second_value, "A" if second_value == 1 else str(second_value),
                            cards.SUITS[int(self.np_random.integers(len(cards.SUITS)))])
        pair = [first, second]
        if self.np_random.random() <= 0.5:
            pair.reverse()
        return pair

    def _step_game(self, action: int) -> tuple[float, bool]:
        if len(self.formula) > MAX_TOKENS:
            self._overlong = True  # step() turns this into truncated=True
            return -1.0, False
        token = self.action_names[action]
        if token == "=":
            self.solved = self._scores()
            return (10.0 if self.solved else -1.0), True
        if _is_number(token) and not self._card_unused(int(token)):
            if self.invalid_pick == "blank":
                self.formula.append(BLANK)
            return -1.0, False
        self.formula.append(token)
        return 0.0, False

    def step(self, action):
        # The base truncates only at max_steps; GymCards' length limit is a second truncation.
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, reward, terminated, truncated or self._overlong, info

    def _scores(self) -> bool:
        """GymCards' '=' test: both cards used and the formula's value is 12."""
        return len(self.numbers_used) == len(self.cards) and _evaluate(self.formula) == TARGET

    @property
    def shown(self) -> list[str]:
        """The formula's tokens without its blanks: what the frame lets one read."""
        return [t for t in self.formula if t != BLANK]

    @property
    def numbers_used(self) -> list[int]:
        return [int(t) for t in self.formula if _is_number(t)]

    def _card_unused(self, value: int) -> bool:
        have = sum(c.value == value for c in self.cards)
        return self.numbers_used.count(value) < have

    # --- oracle --------------------------------------------------------------------------------
    @oracle_query("Is the formula complete and does it evaluate to 12?")
    def _complete_and_12(self) -> bool:
        f = self.shown
        shape = len(f) == 3 and _is_number(f[0]) and f[1] in OPERATORS and _is_number(f[2])
        return shape and _evaluate(self.formula) == TARGET

    @oracle_query("Does the formula end with a number and not yet have an operator?")
    def _needs_operator(self) -> bool:
        f = self.shown
        return bool(f) and _is_number(f[-1]) and not any(t in OPERATORS for t in f)

    @oracle_query("Is '+' a better choice based on remaining values?")
    def _plus_reaches_target(self) -> bool:
        return sum(c.value for c in self.cards) == TARGET

    @oracle_query("Is the formula empty or ends with an operator?")
    def _needs_number(self) -> bool:
        f = self.shown
        return not f or f[-1] in OPERATORS

    @oracle_query("Is the formula at 5 tokens and not yet evaluated?")
    def _at_token_limit(self) -> bool:
        return len(self.formula) >= MAX_TOKENS

    # One query per card value k (the predicate depends on k, so each gets its own method).
    _value_1_unused = _unused_value_query(1)
    _value_2_unused = _unused_value_query(2)
    _value_3_unused = _unused_value_query(3)
    _value_4_unused = _unused_value_query(4)
    _value_5_unused = _unused_value_query(5)
    _value_6_unused = _unused_value_query(6)
    _value_7_unused = _unused_value_query(7)
    _value_8_unused = _unused_value_query(8)
    _value_9_unused = _unused_value_query(9)
    _value_10_unused = _unused_value_query(10)

    def is_success(self) -> bool:
        return self.solved

    def describe(self) -> str:
        shown = ", ".join(f"{c.label()} (value {c.value})" for c in self.cards)
        formula = " ".join(self.shown) if self.shown else "(empty)"
        n, blanks = len(self.formula), len(self.formula) - len(self.shown)
        count = f"{n} token{'' if n == 1 else 's'}" + (f", {blanks} of them blank from refused numbers" if blanks else "")
        return (f"Cards: {shown}. Formula: {formula} ({count}). "
                f"Goal: use both cards with '+' or '*' so that the formula evaluates to {TARGET}, then '='.")

    # --- drawing -------------------------------------------------------------------------------
    def _draw(self) -> np.ndarray:
        img = _table(tuple(self.cards)).copy()
        text = " ".join(self.formula)
        if text.strip():  # blanks alone draw nothing
            cards.paste_text(img, (14, _FORMULA_Y), text, cards.fitted_size(text, 48, cards.CANVAS - 28), "white")
        return np.array(img)


@lru_cache(maxsize=64)
def _table(hand: tuple[cards.Card, ...]) -> Image.Image:
    """The part of the frame fixed for an episode: the table, the cards and the "Formula:" label."""
    img = cards.blank(cards.TABLE_GREEN).copy()
    for x, card in zip(_CARD_XS, hand):
        cards.paste_card(img, card, (x, _CARD_Y), _CARD_W, _CARD_H)
    ImageDraw.Draw(img).text((14, _LABEL_Y), "Formula:", fill="white", font=cards.font(32))
    return img
