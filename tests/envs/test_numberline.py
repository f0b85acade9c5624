import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from cerl_deploy.envs import make_env
from cerl_deploy.envs.numberline import NumberLineEnv
from cerl_deploy.executor import Executor
from cerl_deploy.tree import TreeSpec

TREE = Path(__file__).resolve().parents[2] / "examples" / "trees" / "numberline.json"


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


def test_check_env_passes_without_warnings():
    assert checker_warnings(NumberLineEnv()) == []


def test_same_seed_same_trajectory():
    a, b = NumberLineEnv(), NumberLineEnv()
    actions = np.random.default_rng(0).integers(0, 2, size=60)
    obs_a, info_a = a.reset(seed=7)
    obs_b, info_b = b.reset(seed=7)
    assert np.array_equal(obs_a, obs_b) and info_a == info_b
    for i, action in enumerate(actions):
        out_a, out_b = a.step(action), b.step(action)
        assert np.array_equal(out_a[0], out_b[0])
        assert out_a[1:] == out_b[1:]
        if out_a[2] or out_a[3]:
            a.reset(seed=100 + i)
            b.reset(seed=100 + i)


def test_start_differs_from_target_and_stays_on_the_line():
    env = NumberLineEnv()
    for seed in range(200):
        env.reset(seed=seed)
        assert env.position != env.target
        assert 0 <= env.position <= 5 and 0 <= env.target <= 5


def test_rewards_follow_gymcards():
    env = NumberLineEnv()
    env.reset(seed=0)
    env.position, env.target = 2, 4
    _, reward, terminated, _, _ = env.step(0)  # away from the target
    assert (reward, terminated, env.position) == (-1.0, False, 1)
    _, reward, terminated, _, _ = env.step(1)  # closer, not there yet
    assert (reward, terminated, env.position) == (0.0, False, 2)
    env.step(1)
    _, reward, terminated, truncated, info = env.step(1)  # reaches it
    assert (reward, terminated, truncated, info["success"]) == (1.0, True, False, True)


def test_pushing_against_the_end_is_penalised_and_clipped():
    env = NumberLineEnv()
    env.reset(seed=0)
    env.position, env.target = 0, 3
    _, reward, _, _, _ = env.step(0)
    assert (reward, env.position) == (-1.0, 0)
    env.position, env.target = 5, 3
    _, reward, _, _, _ = env.step(1)
    assert (reward, env.position) == (-1.0, 5)


def test_truncates_after_ten_steps():
    env = NumberLineEnv()
    env.reset(seed=0)
    env.position, env.target = 0, 5
    for step in range(1, 11):
        _, _, terminated, truncated, info = env.step(0)
        assert not terminated and truncated == (step == 10)
    assert info["success"] is False


def test_oracle_answers_from_state():
    env = NumberLineEnv()
    env.reset(seed=0)
    env.position, env.target = 1, 3
    assert env.answer("Is current position less than target?")
    assert not env.answer("Is current position greater than target?")
    env.position = 4
    assert env.answer("Is current position greater than target?")
    assert not env.answer("Is current position less than target?")


def test_tree_queries_and_actions_are_known():
    assert tree_functions("condition") <= set(NumberLineEnv.ORACLE)
    assert tree_functions("action") <= set(NumberLineEnv.action_names)
    assert NumberLineEnv.action_names == ("MOVE_LEFT", "MOVE_RIGHT")


@pytest.mark.parametrize("size", [64, 128])
def test_observation_shape_and_dtype(size):
    env = NumberLineEnv(image_size=size)
    obs, info = env.reset(seed=1)
    assert obs.shape == (size, size, 3) and obs.dtype == np.uint8
    assert env.observation_space.contains(obs)
    assert "Target" in info["text"] and "Current" in info["text"]
    obs, *_ = env.step(1)
    assert obs.shape == (size, size, 3) and obs.dtype == np.uint8


def test_frame_shows_the_state():
    env = NumberLineEnv()
    env.reset(seed=0)
    env.position, env.target = 1, 3
    first = env._observe().copy()
    env.position = 2
    assert not np.array_equal(first, env._observe())


def test_registered_and_made_by_name():
    env = make_env("numberline", image_size=64)
    assert isinstance(env, NumberLineEnv) and env.image_size == 64


def test_oracle_driven_tree_always_succeeds():
    env = NumberLineEnv()
    wins = sum(play_tree(env, 1_000_000 + i)["success"] for i in range(100))
    assert wins == 100
