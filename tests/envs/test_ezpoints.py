"""EZPointsEnv: the deal, GymCards' formula rules, the oracle, the text and the frame.

The generic checks (env checker, determinism, tree, observation space, registration, the
oracle-driven tree's success rate) run over every task in test_registry.py.
"""

from pathlib import Path

import numpy as np
import pytest

from cerl_deploy.tasks.cards import Card
from cerl_deploy.tasks.ezpoints.env import EZPointsEnv
from cerl_deploy.errors import CerlError
from cerl_deploy.tree import TreeSpec

TREE = Path(__file__).resolve().parents[2] / "examples" / "trees" / "ezpoints.json"

COMPLETE = "Is the formula complete and does it evaluate to 12?"
NEEDS_OP = "Does the formula end with a number and not yet have an operator?"
PLUS = "Is '+' a better choice based on remaining values?"
NEEDS_NUMBER = "Is the formula empty or ends with an operator?"
AT_LIMIT = "Is the formula at 5 tokens and not yet evaluated?"


def unused(k):
    return f"Is '{k}' visible in cards and not in the formula?"


def with_cards(env, *values):
    """Replace the env's cards by cards of the given values."""
    env.cards = [Card(v, str(v), "HS"[i % 2]) for i, v in enumerate(values)]


def press(env, *labels):
    """Step the given action labels; return the last step's (reward, terminated, truncated, info)."""
    for label in labels:
        _, reward, terminated, truncated, info = env.step(env.action_index(label))
    return reward, terminated, truncated, info


def test_cards_always_admit_a_solution():
    env = EZPointsEnv()
    seen_pairs, ten_faces = set(), set()
    for seed in range(400):
        env.reset(seed=seed)
        x, y = (c.value for c in env.cards)
        assert 2 <= x <= 10 and 2 <= y <= 10
        assert x + y == 12 or x * y == 12
        seen_pairs.add((x, y))
        ten_faces.update(c.rank for c in env.cards if c.value == 10)
    assert (3, 4) in seen_pairs and (4, 3) in seen_pairs  # both orders occur
    assert ten_faces == {"10", "J", "Q", "K"}  # J/Q/K only as the first card (GymCards' 'T' otherwise)


def test_invalid_number_is_penalised_and_appends_a_blank_like_gymcards():
    env = EZPointsEnv()
    env.reset(seed=0)
    with_cards(env, 3, 4)
    reward, terminated, truncated, _ = press(env, "5")
    assert (reward, terminated, truncated, env.formula) == (-1.0, False, False, [" "])
    press(env, "3")
    reward, terminated, _, _ = press(env, "3")  # the only 3 is used already
    assert (reward, terminated, env.formula) == (-1.0, False, [" ", "3", " "])


def test_skip_option_keeps_the_formula_unchanged():
    env = EZPointsEnv(invalid_pick="skip")
    env.reset(seed=0)
    with_cards(env, 3, 4)
    reward, terminated, truncated, _ = press(env, "5")
    assert (reward, terminated, truncated, env.formula) == (-1.0, False, False, [])
    press(env, "3")
    reward, terminated, _, _ = press(env, "3")
    assert (reward, terminated, env.formula) == (-1.0, False, ["3"])


def test_invalid_pick_option_is_checked():
    with pytest.raises(CerlError, match="invalid_pick"):
        EZPointsEnv(invalid_pick="ignore")


def test_blanks_read_as_whitespace_when_scored():
    env = EZPointsEnv()
    env.reset(seed=0)
    with_cards(env, 3, 4)
    press(env, "9", "3", "*", "9", "4")  # " 3* 4" with blanks in it: 12
    assert env.formula == [" ", "3", "*", " ", "4"]
    assert env.answer(COMPLETE)
    reward, terminated, truncated, info = press(env, "=")
    assert (reward, terminated, truncated, info["success"]) == (10.0, True, False, True)
    env.reset(seed=0)
    with_cards(env, 3, 4)
    press(env, "3", "9", "4")  # "3 4": two numbers apart, which does not parse
    reward, terminated, _, _ = press(env, "=")
    assert (reward, terminated) == (-1.0, True)


def test_three_times_four_scores():
    env = EZPointsEnv()
    env.reset(seed=0)
    with_cards(env, 3, 4)
    assert press(env, "3", "*", "4")[0] == 0.0
    reward, terminated, truncated, info = press(env, "=")
    assert (reward, terminated, truncated, info["success"]) == (10.0, True, False, True)


@pytest.mark.parametrize("cards,labels", [
    ((3, 4), ("3", "+", "4")),       # wrong value
    ((3, 4), ("3", "*")),            # does not parse
    ((3, 4), ("3",)),                # one card unused
    ((3, 9), ("3", "9")),            # a number after a number concatenates: 39
    ((3, 4), ()),                    # '=' on the empty formula
])
def test_wrong_formula_fails(cards, labels):
    env = EZPointsEnv()
    env.reset(seed=0)
    with_cards(env, *cards)
    for label in labels:
        env.step(env.action_index(label))
    assert env.formula == list(labels)
    reward, terminated, _, info = press(env, "=")
    assert (reward, terminated, info["success"]) == (-1.0, True, False)


def test_operators_are_accepted_anywhere_like_gymcards():
    env = EZPointsEnv()
    env.reset(seed=0)
    with_cards(env, 3, 4)
    press(env, "+", "3", "*", "4")  # GymCards' eval reads "+3*4" = 12
    assert env.formula == ["+", "3", "*", "4"]
    reward, _, _, info = press(env, "=")
    assert (reward, info["success"]) == (10.0, True)


def test_more_than_five_tokens_truncates():
    env = EZPointsEnv()
    env.reset(seed=0)
    with_cards(env, 3, 4)
    for _ in range(6):  # the formula may grow to 6 tokens
        reward, terminated, truncated, _ = press(env, "+")
        assert (reward, terminated, truncated) == (0.0, False, False)
    reward, terminated, truncated, info = press(env, "=")  # the next step is refused
    assert (reward, terminated, truncated, info["success"]) == (-1.0, False, True, False)


def test_invalid_picks_alone_end_the_episode_at_the_seventh_step():
    env = EZPointsEnv()
    env.reset(seed=0)
    with_cards(env, 3, 4)
    for step in range(1, 8):
        _, reward, terminated, truncated, _ = env.step(env.action_index("9"))
        assert (reward, terminated, truncated) == (-1.0, False, step == 7)
    assert env.formula == [" "] * 6


def test_max_steps_safety_net_of_the_skip_option():
    env = EZPointsEnv(max_steps=20, invalid_pick="skip")
    env.reset(seed=0)
    with_cards(env, 3, 4)
    for step in range(1, 21):
        _, reward, terminated, truncated, _ = env.step(env.action_index("9"))
        assert (reward, terminated, truncated) == (-1.0, False, step == 20)


def test_oracle_answers_from_state():
    env = EZPointsEnv()
    env.reset(seed=0)
    with_cards(env, 5, 7)
    expect = {COMPLETE: False, NEEDS_OP: False, PLUS: True, NEEDS_NUMBER: True, AT_LIMIT: False}
    assert {q: env.answer(q) for q in expect} == expect
    assert [k for k in range(1, 11) if env.answer(unused(k))] == [5, 7]
    press(env, "7")
    assert env.answer(NEEDS_OP) and not env.answer(NEEDS_NUMBER)
    assert [k for k in range(1, 11) if env.answer(unused(k))] == [5]
    press(env, "+")
    assert env.answer(NEEDS_NUMBER) and not env.answer(NEEDS_OP) and not env.answer(COMPLETE)
    press(env, "5")
    assert env.answer(COMPLETE) and not env.answer(NEEDS_NUMBER) and not env.answer(NEEDS_OP)
    assert not any(env.answer(unused(k)) for k in range(1, 11))
    with_cards(env, 6, 6)  # a pair of equal values: both can be used
    env.formula = ["6"]
    assert env.answer(unused(6))
    with_cards(env, 6, 2)
    env.formula = []
    assert not env.answer(PLUS)
    env.formula = ["+", "+", "+", "+", "+"]
    assert env.answer(AT_LIMIT) and env.answer(NEEDS_NUMBER)


def test_oracle_reads_the_shown_tokens_and_counts_blanks_for_the_limit():
    env = EZPointsEnv()
    env.reset(seed=0)
    with_cards(env, 5, 7)
    env.formula = ["7", " "]  # a blank after a number: still needs an operator, not a number
    assert env.answer(NEEDS_OP) and not env.answer(NEEDS_NUMBER)
    env.formula = ["7", "+", " "]
    assert env.answer(NEEDS_NUMBER) and not env.answer(NEEDS_OP)
    env.formula = [" ", "7", "+", " ", "5"]
    assert env.answer(COMPLETE) and env.answer(AT_LIMIT)  # five tokens, two of them blank
    env.formula = [" ", " "]
    assert env.answer(NEEDS_NUMBER) and not env.answer(AT_LIMIT)


def test_describe_lists_cards_and_formula():
    env = EZPointsEnv()
    env.reset(seed=0)
    env.cards = [Card(10, "K", "S"), Card(2, "2", "H")]
    env.formula = ["10", "+"]
    text = env.describe()
    assert "K of Spades (value 10)" in text and "2 of Hearts" in text and "10 + (2 tokens)" in text
    env.formula = ["10", " ", "+"]
    assert "Formula: 10 + (3 tokens, 1 of them blank from refused numbers)" in env.describe()


def test_tree_asks_fifteen_queries_and_actions_are_gymcards():
    assert len(TreeSpec.load(TREE).vocabulary) == 15
    assert EZPointsEnv.action_names == tuple(str(k) for k in range(1, 11)) + ("+", "*", "=")


@pytest.mark.parametrize("size", [64, 128])
def test_the_longest_formula_still_fits_the_frame(size):
    env = EZPointsEnv(image_size=size)
    env.reset(seed=1)
    env.formula = ["10", "*", "*", "+", "10", "+"]
    assert env._observe().shape == (size, size, 3)


def test_frame_shows_the_formula():
    env = EZPointsEnv()
    env.reset(seed=0)
    before = env._observe().copy()
    env.formula = ["3"]
    assert not np.array_equal(before, env._observe())
