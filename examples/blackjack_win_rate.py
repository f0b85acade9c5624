"""The exact win rate of a BlackJack tree's policy under the env's rules, and of the best policies.

The env (``cerl_deploy.tasks.blackjack.env``) plays gymnasium's Blackjack with ``natural=False,
sab=False`` from an infinite deck (1 = Ace and 2..9 each 1/13, ten-valued 4/13; the dealer stands
on 17, soft 17 included). With an infinite deck the dealer's final score depends only on the
face-up card, and the player's decision only on their hand value and that card, so the win rate is
a finite sum, computed here in exact fractions. The tree is ticked by the package's executor with
the env's own oracle answering its conditions (the tree the oracle plays, i.e. what a perfect
condition classifier plays), so the figure is that of the tree file, not of a hand copy of it.

    python examples/blackjack_win_rate.py                     # the oracle tree, examples/trees/blackjack.json
    python examples/blackjack_win_rate.py --monte-carlo 100000 --seed 0

Prints win / draw / loss rates and the expected reward of the tree, of the policy that maximizes
the win rate and of the one that maximizes the expected reward (basic strategy for these rules).
On 100 evaluation episodes a 39% policy scores anywhere in about [30, 49]% (Wilson 95%).
"""

from __future__ import annotations

import argparse
from fractions import Fraction
from functools import lru_cache
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
from gymnasium.envs.toy_text.blackjack import draw_card, sum_hand

from cerl_deploy.tasks.blackjack.env import BlackjackEnv
from cerl_deploy.tasks.cards import Card
from cerl_deploy.executor import Executor
from cerl_deploy.tree import TreeSpec

TREE = Path(__file__).resolve().parent / "trees" / "blackjack.json"
CARDS = {v: Fraction(4 if v == 10 else 1, 13) for v in range(1, 11)}  # infinite deck (gymnasium's `deck`)
# A hand is (sum of card values with aces as 1, holds an ace): all that gymnasium's rules read.
Hand = tuple[int, bool]
Policy = Callable[[Hand, int], str]  # (player hand, dealer's face-up value) -> "STICK" | "HIT"


class Outcome(NamedTuple):
    win: Fraction
    draw: Fraction

    @property
    def loss(self) -> Fraction:
        return 1 - self.win - self.draw

    @property
    def expected_reward(self) -> Fraction:
        return self.win - self.loss


def value(hand: Hand) -> int:
    """gymnasium's ``sum_hand``: a usable ace counts 11."""
    total, ace = hand
    return total + 10 if ace and total + 10 <= 21 else total


def add(hand: Hand, card: int) -> Hand:
    return hand[0] + card, hand[1] or card == 1


@lru_cache(maxsize=None)
def dealer_scores(up: int) -> dict[int, Fraction]:
    """The dealer's final score given the face-up card (0 = bust), over the hidden and drawn cards."""
    scores: dict[int, Fraction] = {}

    def play(hand: Hand, p: Fraction) -> None:
        if value(hand) >= 17:
            score = 0 if value(hand) > 21 else value(hand)
            scores[score] = scores.get(score, Fraction(0)) + p
            return
        for card, q in CARDS.items():
            play(add(hand, card), p * q)

    for hidden, q in CARDS.items():
        play(add((up, up == 1), hidden), q)
    return scores


def stick_outcome(hand: Hand, up: int) -> Outcome:
    mine = value(hand)
    scores = dealer_scores(up)
    return Outcome(sum((p for s, p in scores.items() if s < mine), Fraction(0)), scores.get(mine, Fraction(0)))


def win_rate(policy: Policy) -> Outcome:
    """The exact outcome rates of ``policy`` from gymnasium's deal (dealer's up card, two player cards)."""

    @lru_cache(maxsize=None)
    def play(hand: Hand, up: int) -> Outcome:
        if policy(hand, up) == "STICK":
            return stick_outcome(hand, up)
        win = draw = Fraction(0)
        for card, q in CARDS.items():
            after = add(hand, card)
            if value(after) <= 21:  # a bust is a loss
                o = play(after, up)
                win, draw = win + q * o.win, draw + q * o.draw
        return Outcome(win, draw)

    return _over_deals(play)


def best_outcome(key: Callable[[Outcome], Fraction]) -> Outcome:
    """The outcome rates of the policy that maximizes ``key`` at every decision (dynamic programming)."""

    @lru_cache(maxsize=None)
    def play(hand: Hand, up: int) -> Outcome:
        stick = stick_outcome(hand, up)
        win = draw = Fraction(0)
        for card, q in CARDS.items():
            after = add(hand, card)
            if value(after) <= 21:
                o = play(after, up)
                win, draw = win + q * o.win, draw + q * o.draw
        hit = Outcome(win, draw)
        return hit if key(hit) > key(stick) else stick

    return _over_deals(play)


def _over_deals(play: Callable[[Hand, int], Outcome]) -> Outcome:
    win = draw = Fraction(0)
    for up, pu in CARDS.items():
        for first, p1 in CARDS.items():
            for second, p2 in CARDS.items():
                o = play(add((first, first == 1), second), up)
                win, draw = win + pu * p1 * p2 * o.win, draw + pu * p1 * p2 * o.draw
    return Outcome(win, draw)


def tree_policy(tree: str | Path = TREE) -> Policy:
    """The tree ticked with the env's oracle on a hand and a face-up card (only their values matter)."""
    spec = TreeSpec.load(tree)
    executor = Executor(spec)
    env = BlackjackEnv(image_size=32)
    queries = spec.vocabulary

    @lru_cache(maxsize=None)  # a few hundred distinct (hand, card) pairs
    def policy(hand: Hand, up: int) -> str:
        total, ace = hand
        env.player = [Card(1, "A", "S"), Card(total - 1, "2", "S")] if ace else [Card(total, "2", "S")]
        env.dealer = [Card(up, "A" if up == 1 else "2", "S"), Card(10, "K", "S")]
        return executor.tick(lambda query_id: env.answer(queries[query_id])).action

    return policy


def monte_carlo(policy: Policy, hands: int, seed: int) -> Outcome:
    """``hands`` hands dealt with gymnasium's ``draw_card`` (dealer first), scored by its rules."""
    rng = np.random.default_rng(seed)
    wins = draws = 0
    for _ in range(hands):
        dealer = [draw_card(rng), draw_card(rng)]
        player = [draw_card(rng), draw_card(rng)]
        while policy((sum(player), 1 in player), dealer[0]) == "HIT":
            player.append(draw_card(rng))
            if sum_hand(player) > 21:
                break
        if sum_hand(player) > 21:
            continue
        while sum_hand(dealer) < 17:
            dealer.append(draw_card(rng))
        mine, theirs = sum_hand(player), (0 if sum_hand(dealer) > 21 else sum_hand(dealer))
        wins += mine > theirs
        draws += mine == theirs
    return Outcome(Fraction(wins, hands), Fraction(draws, hands))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tree", default=str(TREE))
    parser.add_argument("--monte-carlo", type=int, default=0, metavar="HANDS", help="Also deal this many hands.")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    policy = tree_policy(args.tree)
    rows = [(f"tree {Path(args.tree).name} (oracle conditions)", win_rate(policy)),
            ("best win rate", best_outcome(lambda o: o.win)),
            ("best expected reward", best_outcome(lambda o: o.expected_reward))]
    if args.monte_carlo:
        rows.append((f"tree, {args.monte_carlo:,} hands (seed {args.seed})", monte_carlo(policy, args.monte_carlo, args.seed)))
    print(f"{'policy':<44} {'win %':>8} {'draw %':>8} {'loss %':>8} {'E[reward]':>10}")
    for name, o in rows:
        print(f"{name:<44} {100 * float(o.win):8.3f} {100 * float(o.draw):8.3f} {100 * float(o.loss):8.3f} "
              f"{float(o.expected_reward):10.4f}")


if __name__ == "__main__":
    main()
