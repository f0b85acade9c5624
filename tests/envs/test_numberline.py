"""NumberLineEnv: GymCards' rules, the oracle, the text and the frame.

The generic checks (env checker, determinism, tree, observation space, registration, the
oracle-driven tree's success rate) run over every task in test_registry.py.
"""

import numpy as np

from cerl_deploy.tasks.numberline.env import NumberLineEnv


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


def test_action_labels():
    assert NumberLineEnv.action_names == ("MOVE_LEFT", "MOVE_RIGHT")


def test_text_shows_target_and_current():
    env = NumberLineEnv()
    _, info = env.reset(seed=1)
    assert "Target" in info["text"] and "Current" in info["text"]


def test_frame_shows_the_state():
    env = NumberLineEnv()
    env.reset(seed=0)
    env.position, env.target = 1, 3
    first = env._observe().copy()
    env.position = 2
    assert not np.array_equal(first, env._observe())
