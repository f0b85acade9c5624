import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from cerl_deploy.envs import make_env
from cerl_deploy.envs.blackjack import BlackjackEnv
from cerl_deploy.envs.cards import Card
from cerl_deploy.executor import Executor
from cerl_deploy.tree import TreeSpec

TREE = Path(__file__).resolve().parents[2] / "examples" / "trees" / "blackjack.json"


def tree_functions(kind):
    """The ``function`` strings of every node of type ``kind`` in the task's tree."""
    found, stack = set(), [json.loads(TREE.read_text())]
    while stack:
        node = stack.pop()
        if node["type"] == kind:
            found.add(node["function"])
        stack.extend(node.get("children", []))
    return found


def checker_warnings(env):
    """Warnings from gymnasium's env checker, less the one about a direct instantiation having no spec."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    return [str(w.message) for w in caught if "spec" not in str(w.message)]


def play_tree(env, seed):
    """One episode with the task's tree, its conditions answered by the oracle; returns info."""
    spec = TreeSpec.load(TREE)
    ex = Executor(spec)
    env.reset(seed=seed)
    while True:
        result = ex.tick(lambda qid: env.answer(spec.vocabulary[qid]))
        _, _, terminated, truncated, info = env.step(env.action_index(result.action))
        if terminated or truncated:
            return info


def hand(*values):
    """Cards of the given values (1 = Ace), with arbitrary suits."""
    return [Card(v, {1: "A"}.get(v, str(v)), "HSDC"[i % 4]) for i, v in enumerate(values)]


def test_check_env_passes_without_warnings():
    assert checker_warnings(BlackjackEnv()) == []


def test_same_seed_same_trajectory():
    a, b = BlackjackEnv(), BlackjackEnv()
    actions = np.random.default_rng(0).integers(0, 2, size=80)
    obs_a, info_a = a.reset(seed=11)
    obs_b, info_b = b.reset(seed=11)
    assert np.array_equal(obs_a, obs_b) and info_a == info_b
    for i, action in enumerate(actions):
        out_a, out_b = a.step(action), b.step(action)
        assert np.array_equal(out_a[0], out_b[0])
        assert out_a[1:] == out_b[1:]
        if out_a[2] or out_a[3]:
            a.reset(seed=200 + i)
            b.reset(seed=200 + i)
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


def test_tree_queries_and_actions_are_known():
    assert tree_functions("condition") <= set(BlackjackEnv.ORACLE)
    assert tree_functions("action") <= set(BlackjackEnv.action_names)
    assert BlackjackEnv.action_names == ("STICK", "HIT")


@pytest.mark.parametrize("size", [64, 128])
def test_observation_shape_and_dtype(size):
    env = BlackjackEnv(image_size=size)
    obs, _ = env.reset(seed=1)
    assert obs.shape == (size, size, 3) and obs.dtype == np.uint8
    assert env.observation_space.contains(obs)
    env.player = env.player + hand(1, 1, 1, 2, 2, 2, 2, 3)  # a long hand still fits the frame
    assert env._observe().shape == (size, size, 3)


def test_registered_and_made_by_name():
    env = make_env("blackjack", image_size=64)
    assert isinstance(env, BlackjackEnv) and env.image_size == 64


def test_oracle_driven_tree_win_rate():
    env = BlackjackEnv()
    wins = sum(play_tree(env, 1_000_000 + i)["success"] for i in range(100))
    assert 35 <= wins <= 50
