"""Small own envs and oracles for the custom-env tests (entry points ``tests.helpers.own_envs:...``)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class Corridor(gym.Env):
    """A 1-D corridor of ``length`` cells; the goal is the right end. Image: ``side`` x ``2 * side``.

    ``obs``: ``image`` (uint8 frame), ``dict`` (``{"frame": image, "pos": int}``), ``vector`` (no
    image), ``gray`` (``[H, W]`` uint8). ``names``: give the env ``action_names``. ``success``:
    put ``info["success"]``; otherwise only the final reward says so (``reward`` on arrival).
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, length: int = 4, side: int = 12, obs: str = "image", names: bool = True,
                 success: bool = True, reward: float = 1.0, render_mode: str | None = None):
        self.length, self.side, self.obs_kind, self.put_success, self.reward = length, side, obs, success, reward
        self.render_mode = render_mode
        if names:
            self.action_names = ("left", "right")
        self.action_space = spaces.Discrete(2)
        self.pos = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = int(self.np_random.integers(0, self.length - 1))
        return self._obs(), self._info()

    def step(self, action):
        self.pos = max(0, min(self.length - 1, self.pos + (1 if int(action) == 1 else -1)))
        done = self.pos == self.length - 1
        return self._obs(), self.reward if done else 0.0, done, False, self._info()

    def frame(self) -> np.ndarray:
        image = np.zeros((self.side, 2 * self.side, 3), np.uint8)
        x = int(self.pos * 2 * self.side / self.length)
        image[:, x:x + 2, 0] = 255
        return image

    def render(self):
        return self.frame()

    def _obs(self):
        if self.obs_kind == "dict":
            return {"frame": self.frame(), "pos": self.pos}
        if self.obs_kind == "vector":
            return np.array([self.pos], dtype=np.float32)
        if self.obs_kind == "gray":
            return self.frame()[..., 0]
        return self.frame()

    def _info(self):
        info = {"text": f"at {self.pos} of {self.length}"}
        if self.put_success:
            info["success"] = self.pos == self.length - 1
        return info


def make_corridor(**kwargs) -> Corridor:
    """A factory entry point."""
    return Corridor(**kwargs)


QUERY = "Is the goal to the right?"


def truth(env, obs, info, query):
    return env.pos < env.length - 1


def raising(env, obs, info, query):
    raise ValueError("no sensor")


def not_bool(env, obs, info, query):
    return "yes"


class MethodOracle:
    """One method per query (the query's text in snake case)."""

    def is_the_goal_to_the_right(self, env, obs, info):
        return env.pos < env.length - 1


DICT_ORACLE = {QUERY: lambda env, obs, info: env.pos < env.length - 1}

COUNTED = {"calls": 0}


def fails_after_ten(env, obs, info, query):
    """A ground truth that breaks after ten answers (labels bought before must be kept)."""
    COUNTED["calls"] += 1
    if COUNTED["calls"] > 10:
        raise RuntimeError("sensor unplugged")
    return env.pos < env.length - 1


not_an_env = 42
