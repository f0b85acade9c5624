"""FrozenLake on a fresh random map every episode: the paper's FrozenLake 4x4 and 8x8 tasks.

The game itself is gymnasium's ``FrozenLakeEnv`` (deterministic: ``is_slippery=False``), held by
composition; this module adds the new-map-per-reset loop, the paper's text prompt and the oracle.
"""

from __future__ import annotations

import os
from collections import deque

import numpy as np
import pygame
from gymnasium.envs.toy_text.frozen_lake import FrozenLakeEnv, generate_random_map

from cerl_deploy.tasks.base import CerlEnv, oracle_query, resize_frame
from cerl_deploy.errors import CerlError

# FrozenLakeEnv's first render calls pygame.display.init(), which needs a video driver even for
# the off-screen surface of rgb_array mode; "dummy" works headless (no X server, no warning).
# setdefault: a user's own choice of driver wins. Read at display init, so setting it here suffices.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

LEFT, DOWN, RIGHT, UP = range(4)  # gymnasium's action numbering
MOVES = {LEFT: (0, -1), DOWN: (1, 0), RIGHT: (0, 1), UP: (-1, 0)}  # (d_row, d_col)
SIZES = (4, 8)
# gymnasium's registered time limits: FrozenLake-v1 (4x4) 100 steps, FrozenLake8x8-v1 200.
TIME_LIMITS = {4: 100, 8: 200}
FROZEN_PROBABILITY = 0.8

# FrozenLakeEnv loads and scales its sprites on its first render. A new map needs a new
# FrozenLakeEnv (its constructor is what builds the transition table), but the sprites depend only
# on the cell size, so they are handed over from the previous map's env instead of reloaded.
_SPRITE_ATTRS = ("window_surface", "clock", "ice_img", "ice_crack_imgs", "hole_img", "agent_img",
                 "goal_flag_img", "letter_s_img", "letter_g_img")


class CellFrames:
    """Resized frames assembled from cached cells: what gymnasium would draw, without drawing it.

    gymnasium draws each cell of the lake from what that cell holds alone: its tile, a crack
    pattern fixed by its position, and the agent when it stands there (hidden in a hole). Where the
    box-filter resize maps whole input cells onto whole output cells (the frame side a multiple of
    the output side, the output side a multiple of the grid), each output cell depends only on its
    input cell, so a frame is the mosaic of resized cells keyed by (row, col, tile, agent here).
    A miss renders the real frame, resizes it the usual way and keeps all its cells; on FrozenLake
    4x4 the cache holds at most 16 x 4 x 2 cells. ``tests/envs/test_frozenlake.py`` checks the
    mosaic against fresh renders over many maps and positions. Other sizes: ``usable`` is False.
    """

    def __init__(self, grid: int, window: tuple[int, int], size: int):
        self.grid, self.size = grid, size
        self.usable = window[0] == window[1] and window[0] % size == 0 and size % grid == 0
        self.cell = size // grid
        self.cells: dict[tuple[int, int, bytes, bool], np.ndarray] = {}

    def frame(self, lake: FrozenLakeEnv) -> np.ndarray:
        keys = self._keys(lake)
        cells = self.cells
        if not all(key in cells for key in keys):
            frame = resize_frame(lake.render(), self.size)
            c = self.cell
            for key in keys:
                row, col = key[0], key[1]
                cells[key] = frame[row * c:(row + 1) * c, col * c:(col + 1) * c].copy()
            return frame
        frame = np.empty((self.size, self.size, 3), dtype=np.uint8)
        c = self.cell
        for key in keys:
            row, col = key[0], key[1]
            frame[row * c:(row + 1) * c, col * c:(col + 1) * c] = cells[key]
        return frame

    def _keys(self, lake: FrozenLakeEnv) -> list[tuple[int, int, bytes, bool]]:
        agent = divmod(int(lake.s), lake.ncol)
        return [(row, col, lake.desc[row, col], (row, col) == agent)
                for row in range(self.grid) for col in range(self.grid)]


_CELL_FRAMES: dict[tuple[int, int, tuple[int, int]], CellFrames] = {}
"""One cell cache per (grid size, image size, gymnasium's frame size), shared by every env of the process (the sprites
are gymnasium's fixed art, the same for every map)."""


def valid_path_query(move: str, back: str) -> str:
    """The tree's 'valid path' condition for ``move`` (character-exact: the text is the oracle key)."""
    return (f"Is the next tile after moving {move} not surrounded on three sides by holes or by holes and "
            f"walls, can you immediately continue moving down or right from there to reach the goal, and "
            f"does this move avoid repeatedly alternating between two actions (such as [{move}, {back}] "
            f"followed by another {move})?")


def distances_to_goal(desc: np.ndarray) -> np.ndarray:
    """Steps from each tile to the goal over non-hole tiles (4-neighbour BFS); -1 where unreachable.

    Holes are never entered (falling in ends the episode), so they get -1 too.
    """
    nrow, ncol = desc.shape
    dist = np.full((nrow, ncol), -1, dtype=np.int64)
    goal = tuple(np.argwhere(desc == b"G")[0])
    dist[goal] = 0
    queue = deque([goal])
    while queue:
        r, c = queue.popleft()
        for dr, dc in MOVES.values():
            nr, nc = r + dr, c + dc
            if 0 <= nr < nrow and 0 <= nc < ncol and dist[nr, nc] < 0 and desc[nr, nc] != b"H":
                dist[nr, nc] = dist[r, c] + 1
                queue.append((nr, nc))
    return dist


def _load_fast_sprites(lake: FrozenLakeEnv) -> None:
    """Have ``lake`` load its sprites, then store its full-cell tiles in the canvas's pixel format.

    gymnasium keeps the tiles as per-pixel-alpha surfaces, so each of the 64 tile blits of an 8x8
    frame is an alpha blend; the tiles are fully opaque, so as plain copies they give the same
    pixels in half the render time. A tile with any transparency (new art) is left as it is.
    """
    lake.render()
    canvas = lake.window_surface
    for attr in ("ice_img", "hole_img"):
        img = getattr(lake, attr, None)
        if _is_opaque(img):
            setattr(lake, attr, img.convert(canvas))
    cracks = getattr(lake, "ice_crack_imgs", None)
    if isinstance(cracks, list) and all(_is_opaque(img) for img in cracks):
        lake.ice_crack_imgs = [img.convert(canvas) for img in cracks]


def _is_opaque(img: object) -> bool:
    return isinstance(img, pygame.Surface) and pygame.surfarray.array_alpha(img).min() == 255


class RandomFrozenLakeEnv(CerlEnv):
    """
    ## Description

    Cross a frozen lake from the start (top-left) to the goal (bottom-right) without falling into a
    hole. Every episode is played on a new random map: gymnasium's
    `generate_random_map(size, p=0.8, seed=...)` (each tile frozen with probability 0.8, and a
    hole-free path from start to goal guaranteed), with the seed drawn from the env's `np_random`.
    The lake is not slippery: every move goes where it is aimed.

    ## Action Space

    `Discrete(4)`, gymnasium's numbering:

    | Num | Label   | Action                |
    |-----|---------|-----------------------|
    | 0   | `LEFT`  | Move one tile left    |
    | 1   | `DOWN`  | Move one tile down    |
    | 2   | `RIGHT` | Move one tile right   |
    | 3   | `UP`    | Move one tile up      |

    A move into the border leaves the agent where it is.

    ## Observation

    `Box(0, 255, (image_size, image_size, 3), uint8)`: gymnasium's `rgb_array` frame (256x256 for
    4x4, 512x512 for 8x8) shrunk with a box filter. `info["text"]` is the paper's prompt context:
    grid size and goal, every tile as `(r,c)=X`, the agent's row, column and tile, and the previous
    four actions. `info["success"]` says whether the agent stands on the goal.

    ## Rewards

    As gymnasium: 1 for reaching the goal, 0 otherwise.

    ## Starting State

    The agent is at (0, 0), the `S` tile, of a new random map.

    ## Episode End

    - Termination: the agent reaches the goal or falls into a hole.
    - Truncation: `max_steps` steps (default gymnasium's registered limits: 100 for 4x4 as
      `FrozenLake-v1`, 200 for 8x8 as `FrozenLake8x8-v1`). As with gymnasium's `TimeLimit`, the
      step that reaches it is truncated even when it also terminates.

    Checked against gymnasium's own env (`gymnasium.make("FrozenLake8x8-v1", desc=...)`, the
    same maps and actions) in `tests/envs/test_frozenlake_gymnasium.py`.

    ## Oracle

    `(r, c)` is the agent's tile; moving `X` lands on `(r, c)` shifted one tile in direction `X`,
    or on `(r, c)` itself when that would leave the grid. `dist` is the number of moves from a tile
    to the goal over non-hole tiles (4-neighbour BFS, computed once per map; undefined on holes and
    on tiles that cannot reach the goal).

    - `"Does moving X lead to a non-hole tile?"` (X in LEFT, DOWN, RIGHT, UP): the landing tile is
      not a hole.
    - `"Is the next tile after moving X not surrounded on three sides by holes ... (such as [X, Y]
      followed by another X)?"`: moving `X` is a step along a shortest hole-free path to the goal,
      i.e. the move does not bump into the border and `dist(landing) == dist(r, c) - 1`. False when
      `(r, c)` cannot reach the goal (or is the goal). This reads the tree's long question as what
      it is after: a safe move that makes progress towards the goal without oscillating.
    """

    action_names = ("LEFT", "DOWN", "RIGHT", "UP")
    truncate_terminal_step = True  # gymnasium's TimeLimit
    # The map mirrored over its main diagonal (rows for columns) keeps the start and the goal in
    # their corners and turns every move into its partner (right <-> down, left <-> up), so a query's
    # answer there is its partner's here. Used by the supervised fit's transpose augmentation
    # (tests/envs/test_frozenlake.py checks it against the oracle).
    TRANSPOSE_QUERIES = {
        **{f"Does moving {a} lead to a non-hole tile?": f"Does moving {b} lead to a non-hole tile?"
           for a, b in (("LEFT", "UP"), ("UP", "LEFT"), ("RIGHT", "DOWN"), ("DOWN", "RIGHT"))},
        **{valid_path_query(a, back_a): valid_path_query(b, back_b)
           for (a, back_a), (b, back_b) in ((("LEFT", "RIGHT"), ("UP", "DOWN")), (("UP", "DOWN"), ("LEFT", "RIGHT")),
                                            (("RIGHT", "LEFT"), ("DOWN", "UP")), (("DOWN", "UP"), ("RIGHT", "LEFT")))},
    }

    def __init__(self, size: int = 4, image_size: int = 128, max_steps: int | None = None,
                 render_mode: str | None = "rgb_array"):
        if size not in SIZES:
            raise CerlError(f"FrozenLake size must be one of {SIZES}, got {size!r}")
        max_steps = TIME_LIMITS[size] if max_steps is None else max_steps
        super().__init__(image_size=image_size, max_steps=max_steps, render_mode=render_mode)
        self.size = size
        self.lake: FrozenLakeEnv | None = None
        self._dist = np.zeros((size, size), dtype=np.int64)
        self._history: deque[str] = deque(maxlen=4)

    # --- the game ------------------------------------------------------------------------------
    def _reset_game(self) -> None:
        seed = int(self.np_random.integers(2**31))
        self.set_map(generate_random_map(self.size, p=FROZEN_PROBABILITY, seed=seed))

    def set_map(self, desc: list[str]) -> None:
        """Put the agent on the start tile of the map ``desc`` (``size`` rows of S/F/H/G).

        Each reset calls it with a random map; tests call it with a hand-made one after a reset.
        """
        if len(desc) != self.size or any(len(row) != self.size for row in desc):
            raise CerlError(f"a FrozenLake map for this env must be {self.size}x{self.size}, got {desc!r}")
        lake = FrozenLakeEnv(desc=desc, is_slippery=False, render_mode="rgb_array")
        # The start state is the unique S tile, so the inner RNG never matters; seed it anyway
        # so that nothing in the inner env is left unseeded.
        lake.reset(seed=int(self.np_random.integers(2**31)))
        if self.lake is not None and self.lake.ncol == lake.ncol:
            for attr in _SPRITE_ATTRS:
                setattr(lake, attr, getattr(self.lake, attr, None))
        else:
            _load_fast_sprites(lake)
        self.lake = lake
        self._dist = distances_to_goal(lake.desc)
        self._history.clear()

    def _step_game(self, action: int) -> tuple[float, bool]:
        _, reward, terminated, _, _ = self.lake.step(action)
        self._history.append(self.action_names[action])
        return float(reward), bool(terminated)

    def _draw(self) -> np.ndarray:
        return self.lake.render()

    def _observe(self) -> np.ndarray:
        key = (self.size, self.image_size, tuple(self.lake.window_size))
        frames = _CELL_FRAMES.get(key)
        if frames is None:
            frames = _CELL_FRAMES.setdefault(key, CellFrames(self.size, self.lake.window_size, self.image_size))
        if not frames.usable:
            return super()._observe()
        self._frame = frames.frame(self.lake)
        return self._frame

    def close(self) -> None:
        # FrozenLakeEnv.close() calls pygame.quit(), which would pull pygame from under every
        # other env in the process; dropping the reference is enough for an rgb_array surface.
        self.lake = None

    # --- state ---------------------------------------------------------------------------------
    @property
    def position(self) -> tuple[int, int]:
        """The agent's (row, column)."""
        return divmod(int(self.lake.s), self.lake.ncol)

    def tile(self, row: int, col: int) -> str:
        return self.lake.desc[row, col].decode()

    def landing(self, action: int) -> tuple[int, int]:
        """Where ``action`` takes the agent (a move into the border keeps it in place)."""
        row, col = self.position
        d_row, d_col = MOVES[action]
        return min(max(row + d_row, 0), self.size - 1), min(max(col + d_col, 0), self.size - 1)

    def is_success(self) -> bool:
        return self.tile(*self.position) == "G"

    def describe(self) -> str:
        n = self.size
        row, col = self.position
        grid = [", ".join(f"({r},{c})={self.tile(r, c)}" for c in range(n)) for r in range(n)]
        previous = ", ".join(self._history) if self._history else "none"
        return "\n".join([
            f"Game: FrozenLake-v1 on a {n}x{n} grid (goal at ({n - 1},{n - 1})).",
            "Coordinate System: (0, 0) is top-left. Format is (row, column).",
            "Row increases ↓, Column increases →.",
            "",
            "Grid Information:",
            "- S = Start (safe),",
            "- F = Frozen tile (safe),",
            "- H = Hole (dangerous),",
            "- G = Goal (target destination).",
            *(f"- {line}" for line in grid),
            f"- Agent is currently at (row {row}, column {col}), standing on tile '{self.tile(row, col)}'.",
            "",
            "Objective:",
            f"- Reach the goal tile (G) at ({n - 1},{n - 1}) safely and efficiently.",
            "",
            "Previous Actions:",
            f"- {previous}",
            "",
            "Reasoning Guidelines:",
            "- Only RIGHT, DOWN, LEFT, or UP moves are allowed at each step (diagonal or jumping moves "
            "are not permitted).",
        ])

    # --- oracle --------------------------------------------------------------------------------
    def lands_on_non_hole(self, action: int) -> bool:
        return self.tile(*self.landing(action)) != "H"

    def on_shortest_path(self, action: int) -> bool:
        """Whether ``action`` is one move along a shortest hole-free path to the goal."""
        here, there = self.position, self.landing(action)
        remaining = self._dist[here]
        return there != here and remaining > 0 and self._dist[there] == remaining - 1

    @oracle_query("Does moving LEFT lead to a non-hole tile?")
    def _left_non_hole(self) -> bool:
        return self.lands_on_non_hole(LEFT)

    @oracle_query("Does moving DOWN lead to a non-hole tile?")
    def _down_non_hole(self) -> bool:
        return self.lands_on_non_hole(DOWN)

    @oracle_query("Does moving RIGHT lead to a non-hole tile?")
    def _right_non_hole(self) -> bool:
        return self.lands_on_non_hole(RIGHT)

    @oracle_query("Does moving UP lead to a non-hole tile?")
    def _up_non_hole(self) -> bool:
        return self.lands_on_non_hole(UP)

    @oracle_query(valid_path_query("LEFT", "RIGHT"))
    def _left_valid_path(self) -> bool:
        return self.on_shortest_path(LEFT)

    @oracle_query(valid_path_query("DOWN", "UP"))
    def _down_valid_path(self) -> bool:
        return self.on_shortest_path(DOWN)

    @oracle_query(valid_path_query("RIGHT", "LEFT"))
    def _right_valid_path(self) -> bool:
        return self.on_shortest_path(RIGHT)

    @oracle_query(valid_path_query("UP", "DOWN"))
    def _up_valid_path(self) -> bool:
        return self.on_shortest_path(UP)
