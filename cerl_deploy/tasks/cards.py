"""Pillow drawing shared by the GymCards tasks (NumberLine, Blackjack, EZPoints).

GymCards pasted card photos and used DejaVu fonts; here everything is drawn with Pillow primitives
and Pillow's bundled font (``ImageFont.load_default(size=...)``), so the package ships no image
assets and needs no system fonts. Frames are drawn at GymCards' native 300x300 and shrunk by the
env base class, so sizes here are chosen large enough to stay readable at 128x128.

Card faces are cached per (rank, suit, size): a frame is then a few pastes plus a little text.
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numpy as np
from PIL import Image, ImageDraw, ImageFont

CANVAS = 300  # GymCards' native frame size
TABLE_GREEN = "#35654d"  # GymCards' table colour
SUITS = ("C", "D", "H", "S")
SUIT_NAMES = {"C": "Clubs", "D": "Diamonds", "H": "Hearts", "S": "Spades"}
TEN_RANKS = ("10", "J", "Q", "K")
RED = (200, 20, 30)
BLACK = (20, 20, 20)


class Card(NamedTuple):
    """A dealt card: its game value and how it looks (``rank`` is ``A``, ``2``..``10``, ``J``, ``Q``, ``K``)."""

    value: int
    rank: str
    suit: str

    def label(self) -> str:
        return f"{self.rank} of {SUIT_NAMES[self.suit]}"


def deal(value: int, np_random: np.random.Generator) -> Card:
    """Give a card of game ``value`` (1 = Ace, 10 = any ten-valued card) a suit and a face.

    Drawn at the moment the card is dealt (suit first, then the face of a ten-valued card, as
    GymCards' ``draw_card_with_info`` did) and stored, so every later frame shows the same card.
    """
    suit = SUITS[int(np_random.integers(len(SUITS)))]
    if value == 1:
        rank = "A"
    elif value == 10:
        rank = TEN_RANKS[int(np_random.integers(len(TEN_RANKS)))]
    else:
        rank = str(value)
    return Card(value, rank, suit)


@lru_cache(maxsize=None)
def font(size: int) -> ImageFont.FreeTypeFont:
    """Pillow's bundled scalable font at ``size`` pixels (cached: loading costs more than drawing)."""
    return ImageFont.load_default(size=size)  # type: ignore[return-value]


def fitted_size(text: str, max_size: int, max_width: int, min_size: int = 12) -> int:
    """The largest font size (at most ``max_size``, in steps of 2) at which ``text`` fits ``max_width``."""
    size = max_size
    while size > min_size and font(size).getlength(text) > max_width:
        size -= 2
    return size


@lru_cache(maxsize=512)
def text_tile(text: str, size: int, color: str | tuple[int, int, int]) -> Image.Image:
    """``text`` rendered once onto a transparent tile whose origin is the text's origin.

    Rendering glyphs costs ~100 us a string at these sizes and pasting a cached tile ~10 us; the
    strings an env shows are few ("Target: 3", a formula), so caching them keeps ``_draw`` cheap.
    """
    f = font(size)
    _, _, right, bottom = f.getbbox(text)
    tile = Image.new("RGBA", (max(1, int(right) + 1), max(1, int(bottom) + 1)), (0, 0, 0, 0))
    ImageDraw.Draw(tile).text((0, 0), text, font=f, fill=color)
    return tile


def paste_text(canvas: Image.Image, xy: tuple[int, int], text: str, size: int,
               color: str | tuple[int, int, int]) -> None:
    """Draw ``text`` with its origin at ``xy`` (top-left, like ``ImageDraw.text``), from the cache."""
    tile = text_tile(text, size, color)
    canvas.paste(tile, xy, tile)


def suit_color(suit: str) -> tuple[int, int, int]:
    return RED if suit in ("H", "D") else BLACK


def draw_suit(draw: ImageDraw.ImageDraw, suit: str, cx: float, cy: float, size: float) -> None:
    """Draw a suit symbol of height ``size`` centred on (cx, cy) from circles and polygons.

    The bundled font has no suit glyphs, so the symbols are built from shapes.
    """
    fill = suit_color(suit)
    r = size / 4  # lobe radius
    if suit == "D":
        draw.polygon([(cx, cy - size / 2), (cx + size * 0.36, cy), (cx, cy + size / 2), (cx - size * 0.36, cy)], fill=fill)
    elif suit == "H":
        top = cy - size / 2 + r
        for dx in (-r, r):
            draw.ellipse([cx + dx - r, top - r, cx + dx + r, top + r], fill=fill)
        draw.polygon([(cx - 2 * r, top + r * 0.25), (cx + 2 * r, top + r * 0.25), (cx, cy + size / 2)], fill=fill)
    elif suit == "S":
        low = cy + size * 0.12
        for dx in (-r, r):
            draw.ellipse([cx + dx - r, low - r, cx + dx + r, low + r], fill=fill)
        draw.polygon([(cx - 2 * r, low - r * 0.25), (cx + 2 * r, low - r * 0.25), (cx, cy - size / 2)], fill=fill)
        _draw_stem(draw, cx, low, cy + size / 2, r, fill)
    else:  # clubs: three lobes and a stem
        r = size * 0.22
        for lx, ly in ((cx, cy - size / 2 + r), (cx - r * 1.1, cy + r * 0.2), (cx + r * 1.1, cy + r * 0.2)):
            draw.ellipse([lx - r, ly - r, lx + r, ly + r], fill=fill)
        _draw_stem(draw, cx, cy, cy + size / 2, r, fill)


def _draw_stem(draw: ImageDraw.ImageDraw, cx: float, top: float, bottom: float, r: float, fill) -> None:
    draw.polygon([(cx, top), (cx + r * 0.9, bottom), (cx - r * 0.9, bottom)], fill=fill)


@lru_cache(maxsize=256)
def card_image(rank: str, suit: str, width: int, height: int) -> Image.Image:
    """A card face: rounded white card, the rank over a small suit in the top-left corner, a big
    suit symbol in the lower right.

    The corner index is large because stacked cards (a long Blackjack hand) overlap and only their
    left strip shows; there is no upside-down second index, which only blurs at 128x128.
    """
    img = Image.new("RGBA", (width, height), (0, 0, 0, 0))
    draw = ImageDraw.Draw(img)
    radius = max(3, width // 10)
    draw.rounded_rectangle([0, 0, width - 1, height - 1], radius=radius, fill="white", outline=BLACK, width=2)
    img.alpha_composite(_corner_index(rank, suit, width), (max(3, width // 20), 3))
    draw_suit(draw, suit, width * 0.62, height * 0.66, width * 0.46)
    return img


def _corner_index(rank: str, suit: str, card_width: int) -> Image.Image:
    """The rank above a small suit symbol, on a transparent tile."""
    rank_font = font(max(10, int(card_width * 0.36)))
    left, top, right, bottom = rank_font.getbbox(rank)
    suit_size = card_width * 0.18
    tile = Image.new("RGBA", (int(right + 2), int(bottom + suit_size + 6)), (0, 0, 0, 0))
    draw = ImageDraw.Draw(tile)
    draw.text((0, 0), rank, font=rank_font, fill=suit_color(suit))
    draw_suit(draw, suit, max(right / 2, suit_size / 2), bottom + 3 + suit_size / 2, suit_size)
    return tile


@lru_cache(maxsize=16)
def card_back_image(width: int, height: int) -> Image.Image:
    """A face-down card: a rounded white card with a blue, diagonally hatched back."""
    img = Image.new("RGBA", (width, height), (0, 0, 0, 0))
    draw = ImageDraw.Draw(img)
    radius = max(3, width // 10)
    draw.rounded_rectangle([0, 0, width - 1, height - 1], radius=radius, fill="white", outline=BLACK, width=2)
    inset = max(4, width // 12)
    inner_w, inner_h = width - 2 * inset, height - 2 * inset
    # Hatch a separate tile so the lines stop at its edges (Pillow has no clipping).
    back = Image.new("RGBA", (inner_w, inner_h), (30, 60, 150, 255))
    hatch = ImageDraw.Draw(back)
    step = max(6, width // 8)
    for k in range(-inner_h, inner_w + inner_h, step):
        hatch.line([(k, 0), (k + inner_h, inner_h)], fill=(90, 120, 200), width=1)
        hatch.line([(k, inner_h), (k + inner_h, 0)], fill=(90, 120, 200), width=1)
    img.alpha_composite(back, (inset, inset))
    return img


def paste_card(canvas: Image.Image, card: Card | None, xy: tuple[int, int], width: int, height: int) -> None:
    """Paste a card face (or, for ``None``, a face-down card) onto ``canvas`` at ``xy``."""
    face = card_back_image(width, height) if card is None else card_image(card.rank, card.suit, width, height)
    canvas.paste(face, xy, face)


def card_row_offsets(n: int, card_width: int, left: int, right: int, gap: int) -> list[int]:
    """x positions for ``n`` cards laid left to right in [left, right]: side by side with ``gap``
    when they fit, otherwise evenly overlapping so the last card still ends at ``right``."""
    if n <= 1:
        return [left] * n
    step = min(card_width + gap, (right - left - card_width) / (n - 1))
    return [int(left + i * step) for i in range(n)]


@lru_cache(maxsize=8)
def blank(color: str, size: int = CANVAS) -> Image.Image:
    """A plain background (cached; callers copy it before drawing)."""
    return Image.new("RGB", (size, size), color)
