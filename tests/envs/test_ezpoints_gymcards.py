"""EZPointsEnv against GymCards' own rules: a port of the reference env, thousands of episodes.

``GymCardsEZPoints`` below is RL4VLM's ``gym-cards/gym_cards/envs/ezpoints.py`` (``EZPointEnv``)
at commit b989b57400ad1010306fe170a547b57e7d21389c, with its game logic kept line for line and
only the drawing left out; its random draws come from a seeded ``random.Random`` instead of the
global ``random`` module. The project's env draws from numpy, so the two cannot share seeds: the
deal is compared as a distribution, and the episodes by giving the reference the project's cards.
"""

from __future__ import annotations

import random
from collections import Counter

import numpy as np
import pytest

from cerl_deploy.tasks import make_env
from cerl_deploy.tasks.ezpoints.env import EZPointsEnv

NUMBER_ACTIONS_TEN = list(range(1, 11))
OPERATOR_ACTIONS = ["+", "*", "="]
EPISODES = 5000
DEALS = 20_000
FRAME = np.zeros((8, 8, 3), dtype=np.uint8)


class GymCardsEZPoints:
    """GymCards' EZPointEnv without its images (step, validity, evaluation and deal as upstream)."""

    def __init__(self, rng: random.Random, target_points: int = 12):
        self.random = rng
        self.target_points = target_points
        self.allowed_numbers = NUMBER_ACTIONS_TEN

    def reset(self, cards_num: list[int] | None = None):
        self.cards_num, self.cards = self._generate_cards()
        if cards_num is not None:  # the project's deal, to play the same episode
            self.cards_num = list(cards_num)
        self.formula = []
        self.used_cards = []

    def step(self, action):
        chosen_action = (self.allowed_numbers[action] if action < len(self.allowed_numbers)
                         else OPERATOR_ACTIONS[action - len(self.allowed_numbers)])
        if len(self.formula) > 5:
            return -1, False, True  # _terminate_step(-1, ..., is_truncated=True)
        if not self._is_valid_action(chosen_action):
            self.formula.append(" ")
            return -1, False, False
        elif chosen_action in self.allowed_numbers:
            self.used_cards.append(chosen_action)
        if chosen_action == "=":
            return self._evaluate_formula(), True, False
        self.formula.append(chosen_action)
        return 0, False, False

    def _generate_cards(self):
        cards_num = [self.random.randint(2, 13) for _ in range(1)]
        suits = ["H", "S", "D", "C"]
        cards_suit = [self.random.choice(suits) for _ in range(1)]
        cards = [y + self._card_num_to_str(x) for x, y in zip(cards_num, cards_suit)]
        cards_num = [min(x, 10) for x in cards_num]
        divisable_list = [1, 2, 3, 4, 6]
        if cards_num[0] in divisable_list and self.random.random() <= 0.5:
            cards_num.append(12 // cards_num[0])
        else:
            cards_num.append(12 - cards_num[0])
        cards.append(self.random.choice(suits) + self._card_num_to_str(cards_num[1]))
        if self.random.random() <= 0.5:
            cards_num = cards_num[::-1]
            cards = cards[::-1]
        return cards_num, cards

    def _card_num_to_str(self, num):
        face_cards = {1: "A", 10: "T", 11: "J", 12: "Q", 13: "K"}
        return face_cards.get(num, str(num))

    def _is_valid_action(self, action):
        if action not in self.allowed_numbers:
            return True
        new_used_cards = self.used_cards + [action]
        return not any(new_used_cards.count(x) > self.cards_num.count(x) for x in new_used_cards)

    def _evaluate_formula(self):
        try:
            # Upstream evals the joined tokens. Here they come only from the digits, '+', '*' and
            # ' ' of this port's own actions, and a formula holds at most two numbers (<= 10**10).
            formula_str = "".join(map(str, self.formula))
            reward = 10 if eval(formula_str) == self.target_points else -1
        except Exception:
            reward = -1
        finally:
            if len(self.used_cards) != 2:
                reward = -1
        return reward


def undrawn_env(**kwargs) -> EZPointsEnv:
    """The project's env with its frame replaced by a constant: the rules are what is compared here."""
    env = EZPointsEnv(image_size=8, **kwargs)
    env._draw = lambda: FRAME
    return env


def play_both(env: EZPointsEnv, seed: int) -> tuple[list, list]:
    """One episode of uniformly random actions in both envs; each step's (reward, terminated,
    truncated, formula) from each."""
    env.reset(seed=seed)
    reference = GymCardsEZPoints(random.Random(seed))
    reference.reset(cards_num=[c.value for c in env.cards])
    actions = np.random.default_rng(seed).integers(0, 13, size=64)
    ours, theirs = [], []
    for action in actions:
        _, reward, terminated, truncated, info = env.step(int(action))
        ours.append((reward, terminated, truncated, env.formula[:]))
        r, te, tr = reference.step(int(action))
        theirs.append((float(r), te, tr, [str(t) for t in reference.formula]))
        assert info["success"] == (reward == 10.0)
        if terminated or truncated or te or tr:
            return ours, theirs
    raise AssertionError("an episode ran past 64 steps")


def test_the_deal_has_gymcards_distribution():
    env = undrawn_env()
    env.reset(seed=0)
    ours = Counter(tuple((c.value, c.rank) for c in env._generate_cards()) for _ in range(DEALS))
    reference = GymCardsEZPoints(random.Random(0))
    as_rank = {"T": "10"}
    theirs = Counter()
    for _ in range(DEALS):
        values, names = reference._generate_cards()
        theirs[tuple((v, as_rank.get(n[1:], n[1:])) for v, n in zip(values, names))] += 1
    assert set(ours) == set(theirs)  # same ordered (value, face) pairs, a 10-valued second card a '10'
    worst = max(abs(ours[k] - theirs[k]) / DEALS for k in theirs)
    assert worst < 0.01  # about 5 standard errors of the difference for the likeliest pair


def test_random_action_episodes_match_gymcards_step_for_step():
    env = undrawn_env()
    lengths = []
    for seed in range(EPISODES):
        ours, theirs = play_both(env, seed)
        assert ours == theirs, f"seed {seed}"
        lengths.append(len(ours))
    assert max(lengths) == 7  # every step appends a token or ends the episode
    assert 5.0 < np.mean(lengths) < 6.0


def test_the_skip_option_is_the_documented_departure():
    env = undrawn_env(invalid_pick="skip")
    diverged = sum(ours != theirs for ours, theirs in (play_both(env, seed) for seed in range(500)))
    assert diverged > 300  # most random episodes pick a number with no card left at some point


@pytest.mark.parametrize("made", [lambda: make_env("ezpoints"), EZPointsEnv])
def test_gymcards_rule_is_the_default(made):
    assert made().invalid_pick == "blank"
