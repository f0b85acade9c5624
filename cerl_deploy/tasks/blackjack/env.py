"""GymCards' Blackjack: gymnasium's Blackjack rules (``natural=False, sab=False``) drawn as cards."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from gymnasium.envs.toy_text.blackjack import cmp, draw_card, is_bust, score, sum_hand, usable_ace
from PIL import Image, ImageDraw

from cerl_deploy.tasks import cards
from cerl_deploy.tasks.base import CerlEnv, oracle_query

# Layout at the native 300x300: dealer on top, player below (as GymCards), larger cards so the
# corner ranks stay readable at 128x128.
_CARD_W, _CARD_H = 80, 112
_DEALER_Y, _PLAYER_Y = 32, 182
_LABEL_SIZE = 24
_MARGIN = 6


class BlackjackEnv(CerlEnv):
    """
    ## Description

    GymCards' Blackjack (RL4VLM), which is gymnasium's `Blackjack-v1` with `natural=False,
    sab=False` rendered as an image. The player starts with two face-up cards, the dealer with one
    face-up and one face-down card, all from an infinite deck (drawn with replacement: 1 = Ace,
    2..9, and four ten-valued cards 10/J/Q/K). The player hits until they stick or bust; then the
    dealer draws until their sum is at least 17, and whoever is closer to 21 without busting
    wins. An Ace counts 11 (a "usable ace") unless that busts the hand.

    The rules are gymnasium's own helpers (`draw_card`, `sum_hand`, `usable_ace`, `is_bust`,
    `score`, `cmp`) fed with `self.np_random`; each dealt card also gets a suit and, when
    ten-valued, a face (10, J, Q or K), drawn with `self.np_random` when it is dealt and stored,
    so the frames of an episode are stable.

    ## Action Space

    `Discrete(2)`:

    | Num | Label   | Effect                                                 |
    |-----|---------|--------------------------------------------------------|
    | 0   | `STICK` | stop; the dealer plays out their hand and the game is scored |
    | 1   | `HIT`   | take one more card                                     |

    ## Observation

    `Box(0, 255, (image_size, image_size, 3), uint8)`, drawn at 300x300 on a green table:
    "Dealer" with the dealer's face-up card and one face-down card at the top, "Player" with the
    player's cards at the bottom (overlapping when there are many). The dealer's hidden card and
    the cards the dealer draws after a stick are never shown, even at the end. `info["text"]`
    describes the visible cards and the player's hand value.

    ## Rewards

    - hit and bust: -1 (terminates);
    - stick: +1 win, -1 loss, 0 draw (a natural blackjack earns no bonus).

    ## Starting state

    Two cards each for the dealer and the player (dealer first), as gymnasium deals them.

    ## Episode end

    - Termination: the player sticks, or hits and busts.
    - Truncation: after `max_steps` steps (default 100; only reachable by never sticking while
      never busting, which the rules make impossible beyond a dozen cards).

    ## Oracle

    `hand` is the player's hand value, `sum_hand(player)` (a usable ace counted as 11); `up` is the
    dealer's face-up card value (1 = Ace).

    | Query | True when |
    |---|---|
    | `Is the player's hand exactly 21?` | `hand == 21` |
    | `Is the player's hand value very high (19 or 20)?` | `hand in (19, 20)` |
    | `Is the dealer's visible card strong (7 to Ace)?` | `up >= 7 or up == 1` |
    | `Is the player's hand in moderate range (17 or 18)?` | `hand in (17, 18)` |
    | `Is the player's hand below 17?` | `hand < 17` |

    `is_success()`: the episode ended with the player winning (reward > 0).
    """

    action_names = ("STICK", "HIT")

    def __init__(self, image_size: int = 128, max_steps: int = 100, render_mode: str | None = "rgb_array"):
        super().__init__(image_size=image_size, max_steps=max_steps, render_mode=render_mode)
        self.dealer: list[cards.Card] = []
        self.player: list[cards.Card] = []
        self.outcome: float | None = None  # the final reward once the episode has ended

    # --- game ----------------------------------------------------------------------------------
    def _deal(self) -> cards.Card:
        return cards.deal(draw_card(self.np_random), self.np_random)

    def _reset_game(self) -> None:
        # Gymnasium's order: the dealer's two cards, then the player's.
        self.dealer = [self._deal(), self._deal()]
        self.player = [self._deal(), self._deal()]
        self.outcome = None

    def _step_game(self, action: int) -> tuple[float, bool]:
        if action == 1:  # hit
            self.player.append(self._deal())
            if is_bust(self.player_values):
                return self._end(-1.0)
            return 0.0, False
        while sum_hand(self.dealer_values) < 17:  # stick: the dealer plays out their hand
            self.dealer.append(self._deal())
        return self._end(cmp(score(self.player_values), score(self.dealer_values)))

    def _end(self, reward: float) -> tuple[float, bool]:
        self.outcome = float(reward)
        return self.outcome, True

    @property
    def player_values(self) -> list[int]:
        return [c.value for c in self.player]

    @property
    def dealer_values(self) -> list[int]:
        return [c.value for c in self.dealer]

    @property
    def hand_value(self) -> int:
        """The player's hand value as gymnasium counts it (a usable ace is 11)."""
        return int(sum_hand(self.player_values))

    # --- oracle --------------------------------------------------------------------------------
    @oracle_query("Is the player's hand exactly 21?")
    def _hand_is_21(self) -> bool:
        return self.hand_value == 21

    @oracle_query("Is the player's hand value very high (19 or 20)?")
    def _hand_is_19_or_20(self) -> bool:
        return self.hand_value in (19, 20)

    @oracle_query("Is the dealer's visible card strong (7 to Ace)?")
    def _dealer_card_strong(self) -> bool:
        up = self.dealer[0].value
        return up >= 7 or up == 1

    @oracle_query("Is the player's hand in moderate range (17 or 18)?")
    def _hand_is_17_or_18(self) -> bool:
        return self.hand_value in (17, 18)

    @oracle_query("Is the player's hand below 17?")
    def _hand_below_17(self) -> bool:
        return self.hand_value < 17

    def is_success(self) -> bool:
        return self.outcome is not None and self.outcome > 0

    def describe(self) -> str:
        up = self.dealer[0]
        ace = " (with a usable ace counted as 11)" if usable_ace(self.player_values) else ""
        text = (f"Dealer's visible card: {up.label()} (value {'1 or 11' if up.value == 1 else up.value}); "
                f"the dealer's other card is face down. "
                f"Player's cards: {', '.join(c.label() for c in self.player)}; "
                f"hand value: {self.hand_value}{ace}.")
        if self.outcome is not None:
            result = {1.0: "won", 0.0: "drew", -1.0: "lost"}[self.outcome]
            text += f" The game is over: the player {result}" + (" (bust)." if self.hand_value > 21 else ".")
        return text

    # --- drawing -------------------------------------------------------------------------------
    def _draw(self) -> np.ndarray:
        img = _table(self.dealer[0]).copy()
        xs = cards.card_row_offsets(len(self.player), _CARD_W, _MARGIN, cards.CANVAS - _MARGIN, gap=8)
        for x, card in zip(xs, self.player):
            cards.paste_card(img, card, (x, _PLAYER_Y), _CARD_W, _CARD_H)
        return np.array(img)


@lru_cache(maxsize=64)
def _table(up_card: cards.Card) -> Image.Image:
    """The part of the frame fixed for an episode: the table, the two labels and the dealer's two
    cards (cached by the face-up card: there are only 52)."""
    img = cards.blank(cards.TABLE_GREEN).copy()
    cards.paste_card(img, up_card, (_MARGIN, _DEALER_Y), _CARD_W, _CARD_H)
    draw = ImageDraw.Draw(img)
    label_font = cards.font(_LABEL_SIZE)
    draw.text((_MARGIN, 4), "Dealer", fill="white", font=label_font)
    draw.text((_MARGIN, _PLAYER_Y - 28), "Player", fill="white", font=label_font)
    cards.paste_card(img, None, (_MARGIN + _CARD_W + 8, _DEALER_Y), _CARD_W, _CARD_H)
    return img
