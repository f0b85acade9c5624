"""Courier: an own task built outside the package (see README.md in this folder).

A courier (blue) on a 5x5 street grid must reach the parcel's address (a green square); grey
blocks are parked cars (they do not block it). The camera rides on the courier: the frame shows
the 9x9 cells around it (the courier in the middle, the city's edge dark beyond it), 8 pixels per
cell, 72x72 pixels; CERL trains at another size and resizes it.

- observation: ``{"camera": uint8 [72, 72, 3], "position": int64 [2]}`` (``--obs-key camera``);
- actions: ``Discrete(4)``: 0 north, 1 south, 2 west, 3 east; the env has no ``action_names``,
  the tree's labels are mapped by ``action_map.json``;
- reward 1 and ``info["success"] = True`` on the parcel, ``terminated``; 30 steps at most;
- ``info["text"]``: where the courier and the parcel are (a VLM's context);
- :func:`truth`: the ground truth of the tree's four conditions, ``(env, obs, info, query) -> bool``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

SIZE, CELL, MAX_STEPS = 5, 8, 30
MOVES = {0: (-1, 0), 1: (1, 0), 2: (0, -1), 3: (0, 1)}  # north, south, west, east


class CourierEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, size: int = SIZE, cars: int = 3, render_mode: str | None = None):
        self.size, self.cars, self.render_mode = int(size), int(cars), render_mode
        self.view = 2 * self.size - 1  # cells across the camera: the whole city from any corner
        side = self.view * CELL
        self.observation_space = spaces.Dict({
            "camera": spaces.Box(0, 255, (side, side, 3), np.uint8),
            "position": spaces.Box(0, self.size - 1, (2,), np.int64),
        })
        self.action_space = spaces.Discrete(4)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        cells = self.np_random.choice(self.size * self.size, size=2 + self.cars, replace=False)
        self.agent, self.goal = divmod(int(cells[0]), self.size), divmod(int(cells[1]), self.size)
        self.parked = [divmod(int(c), self.size) for c in cells[2:]]
        self.steps = 0
        return self._obs(), self._info()

    def step(self, action):
        dr, dc = MOVES[int(action)]
        r, c = self.agent
        self.agent = (min(max(r + dr, 0), self.size - 1), min(max(c + dc, 0), self.size - 1))
        self.steps += 1
        arrived = self.agent == self.goal
        return self._obs(), float(arrived), arrived, not arrived and self.steps >= MAX_STEPS, self._info()

    def render(self):
        return self._draw()

    def _draw(self) -> np.ndarray:
        """The camera frame: the cells around the courier, the courier in the middle."""
        side = self.view * CELL
        frame = np.full((side, side, 3), 15, np.uint8)  # beyond the city's edge
        top, left = self.size - 1 - self.agent[0], self.size - 1 - self.agent[1]  # city cell (0, 0) in view cells
        frame[top * CELL:(top + self.size) * CELL, left * CELL:(left + self.size) * CELL] = 60  # the streets
        for (r, c), color, pad in [*[(p, (150, 150, 150), 2) for p in self.parked],
                                   (self.goal, (40, 200, 60), 1), (self.agent, (50, 110, 240), 2)]:
            y, x = (top + r) * CELL, (left + c) * CELL
            frame[y + pad:y + CELL - pad, x + pad:x + CELL - pad] = color
        return frame

    def _obs(self):
        return {"camera": self._draw(), "position": np.array(self.agent, dtype=np.int64)}

    def _info(self):
        return {"success": self.agent == self.goal,
                "text": f"Courier at row {self.agent[0]}, column {self.agent[1]}; parcel at row {self.goal[0]}, "
                        f"column {self.goal[1]} (rows grow southwards, columns eastwards)."}


QUERIES = {
    "Is the parcel east of the courier?": lambda a, g: g[1] > a[1],
    "Is the parcel west of the courier?": lambda a, g: g[1] < a[1],
    "Is the parcel north of the courier?": lambda a, g: g[0] < a[0],
    "Is the parcel south of the courier?": lambda a, g: g[0] > a[0],
}


def truth(env: CourierEnv, obs, info, query: str) -> bool:
    """The ground truth of a condition, from the env's state."""
    return QUERIES[query](env.agent, env.goal)
