"""RandomFrozenLakeEnv against gymnasium's own FrozenLake: same maps, seeds and actions.

The reference is ``gymnasium.make("FrozenLake-v1" | "FrozenLake8x8-v1", desc=..., is_slippery=False)``
from the installed gymnasium (its registered ``TimeLimit`` included), on the map the project's env
drew. Compared step for step: the agent's state (gymnasium's observation), rewards, terminated,
truncated and so the episode lengths.
"""

from __future__ import annotations

from collections import Counter

import gymnasium as gym
import numpy as np
import pytest

from cerl_deploy.tasks import make_env
from cerl_deploy.tasks.frozenlake.env import DOWN, RIGHT, RandomFrozenLakeEnv

GYM_IDS = {4: "FrozenLake-v1", 8: "FrozenLake8x8-v1"}
# An episode costs 3 ms (4x4) to 6 ms (8x8): a new map, and two FrozenLakeEnvs built on it.
EPISODES = {4: 700, 8: 300}
OPEN_EPISODES = 25  # hole-free lakes: random walks that also run into the time limit
FRAME = np.zeros((8, 8, 3), dtype=np.uint8)


def undrawn(size: int) -> RandomFrozenLakeEnv:
    """The project's env without its frame and text (gymnasium's frames are compared in
    test_frozenlake.py; here the rules are, and drawing would be most of the time)."""
    env = RandomFrozenLakeEnv(size=size, image_size=8)
    env._draw, env.describe = lambda: FRAME, lambda: ""
    return env


def gymnasium_lake(env: RandomFrozenLakeEnv, **kwargs) -> gym.Env:
    desc = [b"".join(row).decode() for row in env.lake.desc]
    return gym.make(GYM_IDS[env.size], desc=desc, is_slippery=False, disable_env_checker=True, **kwargs)


def play_both(env: RandomFrozenLakeEnv, reference: gym.Env, seed: int) -> tuple[int, bool, bool]:
    """Random actions in both until the episode ends; asserts each step agrees; returns the end."""
    state, _ = reference.reset(seed=seed)
    assert env.lake.s == state
    rng = np.random.default_rng(seed)
    for length in range(1, 10_000):
        action = int(rng.integers(4))
        _, reward, terminated, truncated, info = env.step(action)
        state, ref_reward, ref_terminated, ref_truncated, _ = reference.step(action)
        assert (env.lake.s, reward, terminated, truncated) == (state, ref_reward, ref_terminated, ref_truncated), \
            (seed, length)
        assert info["success"] == (ref_reward == 1.0)
        if terminated or truncated:
            return length, terminated, truncated
    raise AssertionError("no episode end")


def test_time_limits_are_gymnasiums():
    for size, gym_id in GYM_IDS.items():
        assert RandomFrozenLakeEnv(size=size).max_steps == gym.spec(gym_id).max_episode_steps
        assert make_env(f"frozenlake-{size}x{size}").max_steps == gym.spec(gym_id).max_episode_steps


@pytest.mark.parametrize("size", sorted(GYM_IDS))
def test_random_maps_and_actions_match_gymnasium(size):
    env = undrawn(size)
    ends = Counter()
    for seed in range(EPISODES[size]):
        env.reset(seed=seed)
        _, terminated, _ = play_both(env, gymnasium_lake(env), seed)
        ends["goal" if env.is_success() else "hole" if terminated else "time"] += 1
    assert ends["hole"] > 0 and (ends["goal"] > 0 or size == 8)  # random walks rarely cross 8x8 lakes


@pytest.mark.parametrize("size", sorted(GYM_IDS))
def test_open_lakes_run_into_gymnasiums_time_limit(size):
    env = undrawn(size)
    env.reset(seed=0)
    lengths = []
    for seed in range(OPEN_EPISODES):
        env.set_map(["S" + "F" * (size - 1)] + ["F" * size] * (size - 2) + ["F" * (size - 1) + "G"])
        env.step_count = 0
        lengths.append(play_both(env, gymnasium_lake(env), seed)[0])
    assert max(lengths) == env.max_steps and min(lengths) < env.max_steps


@pytest.mark.parametrize("size", sorted(GYM_IDS))
def test_reaching_the_goal_on_the_last_allowed_step_is_truncated_too(size):
    shortest = [RIGHT] * (size - 1) + [DOWN] * (size - 1)
    env = RandomFrozenLakeEnv(size=size, max_steps=len(shortest))
    env.reset(seed=0)
    env.set_map(["S" + "F" * (size - 1)] + ["F" * size] * (size - 2) + ["F" * (size - 1) + "G"])
    reference = gymnasium_lake(env, max_episode_steps=len(shortest))
    reference.reset(seed=0)
    for action in shortest:
        ours, theirs = env.step(action)[1:4], reference.step(action)[1:4]
        assert ours == theirs
    assert ours == (1.0, True, True)
