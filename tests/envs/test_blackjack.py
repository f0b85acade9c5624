"""BlackjackEnv: the deal, gymnasium's scoring, the hidden card, the oracle and the text.

The generic checks (env checker, determinism, tree, observation space, registration, the
oracle-driven tree's win rate) run over every task in test_registry.py.
"""

import numpy as np
import pytest

from cerl_deploy.tasks.blackjack.env import BlackjackEnv
from cerl_deploy.tasks.cards import Card


def hand(*values):
    """Cards of the given values (1 = Ace), with arbitrary suits."""
    return [Card(v, {1: "A"}.get(v, str(v)), "HSDC"[i % 4]) for i, v in enumerate(values)]


def test_same_seed_deals_the_same_cards_hidden_one_included():
    a, b = BlackjackEnv(), BlackjackEnv()
    for seed in range(20):
        a.reset(seed=seed)
        b.reset(seed=seed)
        assert a.player == b.player and a.dealer == b.dealer


def test_deals_two_cards_each_with_stable_faces():
    env = BlackjackEnv()
    ten_faces = set()
    for seed in range(300):
        env.reset(seed=seed)
        assert len(env.player) == 2 and len(env.dealer) == 2
        for card in env.player + env.dealer:
            assert 1 <= card.value <= 10 and card.suit in "CDHS"
            assert card.rank == ("A" if card.value == 1 else str(card.value)) or card.value == 10
            if card.value == 10:
                ten_faces.add(card.rank)
    assert ten_faces == {"10", "J", "Q", "K"}


def test_hit_to_bust_loses():
    env = BlackjackEnv()
    env.reset(seed=0)
    env.player = hand(10, 9, 2)  # 21 without a usable ace: any card busts
    _, reward, terminated, truncated, info = env.step(1)
    assert (reward, terminated, truncated, info["success"]) == (-1.0, True, False, False)
    assert len(env.player) == 4 and env.hand_value > 21


def test_hit_without_bust_continues():
    env = BlackjackEnv()
    env.reset(seed=0)
    env.player = hand(2, 3)
    _, reward, terminated, _, _ = env.step(1)
    assert (reward, terminated) == (0.0, False)


@pytest.mark.parametrize("player,dealer,reward", [
    ((10, 9), (10, 8), 1.0),   # 19 beats 18
    ((10, 8), (10, 8), 0.0),   # draw
    ((10, 7), (10, 8), -1.0),  # 17 loses to 18
    ((1, 10), (10, 9), 1.0),   # a natural only wins +1 (natural=False)
])
def test_stick_scores_like_gymnasium(player, dealer, reward):
    env = BlackjackEnv()
    env.reset(seed=0)
    env.player, env.dealer = hand(*player), hand(*dealer)  # the dealer already has >= 17
    _, got, terminated, _, info = env.step(0)
    assert (got, terminated, info["success"]) == (reward, True, reward > 0)
    assert len(env.dealer) == 2


def test_dealer_draws_to_17_after_stick():
    env = BlackjackEnv()
    for seed in range(30):
        env.reset(seed=seed)
        env.dealer = hand(2, 3)
        env.step(0)
        assert len(env.dealer) > 2
        values = [c.value for c in env.dealer]
        total = sum(values) + (10 if 1 in values and sum(values) + 10 <= 21 else 0)
        assert total >= 17


def test_hidden_card_is_never_drawn():
    env = BlackjackEnv()
    env.reset(seed=3)
    before = env._observe().copy()
    env.dealer = [env.dealer[0], Card(1, "A", "S")] + hand(5, 6)
    assert np.array_equal(before, env._observe())
    env.step(0)  # the dealer plays out their hand; still only the up card shows
    assert np.array_equal(before, env._observe())


def test_oracle_answers_from_state():
    env = BlackjackEnv()
    env.reset(seed=0)
    q21, q1920 = "Is the player's hand exactly 21?", "Is the player's hand value very high (19 or 20)?"
    q1718, qlow = "Is the player's hand in moderate range (17 or 18)?", "Is the player's hand below 17?"
    strong = "Is the dealer's visible card strong (7 to Ace)?"
    cases = {(1, 10): q21, (1, 8): q1920, (10, 10): q1920, (1, 6): q1718, (10, 8): q1718,
             (10, 6): qlow, (1, 5): qlow, (1, 1, 9, 10): q21, (1, 10, 10): q21}
    for values, true_query in cases.items():
        env.player = hand(*values)
        for query in (q21, q1920, q1718, qlow):
            assert env.answer(query) == (query == true_query), (values, query)
    for up, is_strong in {1: True, 7: True, 10: True, 6: False, 2: False}.items():
        env.dealer = hand(up, 5)
        assert env.answer(strong) == is_strong


def test_describe_names_the_visible_cards_and_value():
    env = BlackjackEnv()
    env.reset(seed=0)
    env.dealer = [Card(10, "Q", "S"), Card(9, "9", "H")]
    env.player = [Card(1, "A", "H"), Card(6, "6", "C")]
    text = env.describe()
    assert "Q of Spades" in text and "A of Hearts" in text and "6 of Clubs" in text and "17" in text
    assert "9 of Hearts" not in text


def test_action_labels():
    assert BlackjackEnv.action_names == ("STICK", "HIT")


@pytest.mark.parametrize("size", [64, 128])
def test_a_long_hand_still_fits_the_frame(size):
    env = BlackjackEnv(image_size=size)
    env.reset(seed=1)
    env.player = env.player + hand(1, 1, 1, 2, 2, 2, 2, 3)
    assert env._observe().shape == (size, size, 3)
