"""RandomFrozenLakeEnv: fresh maps, gymnasium's frames, the oracle on hand-made maps, rewards and text.

The generic checks (env checker, determinism, tree, observation space, registration, the
oracle-driven tree's success rate) run over both sizes in test_registry.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from gymnasium.envs.toy_text.frozen_lake import FrozenLakeEnv

from cerl_deploy.tasks.base import resize_frame
from cerl_deploy.tasks.frozenlake.env import DOWN, LEFT, RIGHT, UP, RandomFrozenLakeEnv, valid_path_query
from cerl_deploy.errors import CerlError
from cerl_deploy.tree import TreeSpec

TREE = Path(__file__).resolve().parents[2] / "examples" / "trees" / "frozenlake.json"
CLASSIC_4X4 = ["SFFF", "FHFH", "FFFH", "HFFG"]
NAMES = ("LEFT", "DOWN", "RIGHT", "UP")
OPPOSITE = {"LEFT": "RIGHT", "RIGHT": "LEFT", "UP": "DOWN", "DOWN": "UP"}


def answers(env: RandomFrozenLakeEnv) -> dict[str, tuple[bool, bool]]:
    """(non-hole, valid path) for each move, from the oracle's query texts."""
    return {m: (env.answer(f"Does moving {m} lead to a non-hole tile?"), env.answer(valid_path_query(m, OPPOSITE[m])))
            for m in NAMES}


def hand_map(desc: list[str], position: tuple[int, int] | None = None) -> RandomFrozenLakeEnv:
    env = RandomFrozenLakeEnv(size=len(desc))
    env.reset(seed=0)
    env.set_map(desc)
    if position is not None:
        env.lake.s = position[0] * len(desc) + position[1]
    return env


def test_tree_asks_eight_queries_and_actions_are_gymnasiums():
    assert len(TreeSpec.load(TREE).vocabulary) == 8
    assert RandomFrozenLakeEnv.action_names == NAMES  # gymnasium's 0..3


def test_each_reset_draws_a_new_valid_map():
    env = RandomFrozenLakeEnv(size=8)
    env.reset(seed=5)
    maps = set()
    for _ in range(10):
        env.reset()
        desc = env.lake.desc
        assert desc[0, 0] == b"S" and desc[-1, -1] == b"G"
        assert env._dist[0, 0] > 0  # generate_random_map guarantees a path
        maps.add(desc.tobytes())
    assert len(maps) == 10


def test_frame_is_gymnasiums_render():
    # The sprites handed over between maps (and stored as opaque copies) must not change a pixel.
    env = RandomFrozenLakeEnv(size=8, image_size=128)
    env.reset(seed=3)
    obs, *_ = env.step(DOWN)
    desc = [b"".join(row).decode() for row in env.lake.desc]
    reference = FrozenLakeEnv(desc=desc, is_slippery=False, render_mode="rgb_array")
    reference.reset(seed=0)
    reference.step(DOWN)
    assert np.array_equal(obs, resize_frame(reference.render(), 128))


def test_oracle_at_start_of_classic_map():
    env = hand_map(CLASSIC_4X4)
    # LEFT and UP bump into the border: safe, but no progress. RIGHT and DOWN both shorten the path.
    assert answers(env) == {"LEFT": (True, False), "UP": (True, False), "RIGHT": (True, True), "DOWN": (True, True)}


def test_oracle_next_to_a_hole():
    env = hand_map(CLASSIC_4X4, (0, 1))
    assert answers(env) == {
        "DOWN": (False, False),  # (1,1) is a hole
        "RIGHT": (True, True),  # (0,2): distance 4 < 5
        "LEFT": (True, False),  # back to the start: farther
        "UP": (True, False),  # border
    }
    env = hand_map(CLASSIC_4X4, (0, 2))
    assert answers(env) == {
        "DOWN": (True, True),  # (1,2): distance 3
        "RIGHT": (True, False),  # (0,3) is a dead end, distance 5
        "LEFT": (True, False),
        "UP": (True, False),
    }


def test_oracle_beside_the_goal_and_on_it():
    env = hand_map(CLASSIC_4X4, (3, 2))
    assert answers(env) == {"RIGHT": (True, True), "UP": (True, False), "LEFT": (True, False), "DOWN": (True, False)}
    env = hand_map(CLASSIC_4X4, (3, 3))
    assert not any(valid for _, valid in answers(env).values())  # at the goal nothing is progress


def test_oracle_where_the_goal_is_unreachable():
    # (0,3) is cut off by holes: every move is "no valid path"; the non-hole answers still hold.
    env = hand_map(["SFHF", "FFHH", "FFFF", "HFFG"], (0, 3))
    assert answers(env) == {"LEFT": (False, False), "DOWN": (False, False), "RIGHT": (True, False), "UP": (True, False)}


def test_rewards_and_episode_end():
    env = hand_map(CLASSIC_4X4)
    _, reward, terminated, truncated, info = env.step(RIGHT)
    assert (reward, terminated, truncated, info["success"]) == (0.0, False, False, False)
    _, reward, terminated, _, info = env.step(DOWN)  # into the hole at (1,1)
    assert (reward, terminated, info["success"]) == (0.0, True, False)

    env = hand_map(CLASSIC_4X4, (3, 2))
    _, reward, terminated, _, info = env.step(RIGHT)
    assert (reward, terminated, info["success"]) == (1.0, True, True)

    env = RandomFrozenLakeEnv(size=4, max_steps=3)
    env.reset(seed=0)
    ends = [env.step(UP)[2:4] for _ in range(3)]
    assert ends == [(False, False), (False, False), (False, True)]


def test_text_describes_grid_agent_and_last_four_actions():
    env = hand_map(CLASSIC_4X4)
    text = env.describe()
    assert "FrozenLake-v1 on a 4x4 grid (goal at (3,3))" in text
    assert "- (1,0)=F, (1,1)=H, (1,2)=F, (1,3)=H" in text
    assert "Agent is currently at (row 0, column 0), standing on tile 'S'." in text
    assert "Previous Actions:\n- none" in text
    for action in (UP, LEFT, UP, RIGHT, RIGHT):
        _, _, _, _, info = env.step(action)
    assert "Previous Actions:\n- LEFT, UP, RIGHT, RIGHT" in info["text"]
    assert "Agent is currently at (row 0, column 2), standing on tile 'F'." in info["text"]


def test_invalid_size_is_rejected():
    with pytest.raises(CerlError):
        RandomFrozenLakeEnv(size=5)


@pytest.mark.parametrize("size, image_size", [(4, 64), (4, 128), (4, 16), (8, 64)])
def test_cached_cell_frames_equal_fresh_renders(size, image_size):
    """Frames assembled from cached cells are pixel for pixel gymnasium's render, resized, over
    random maps and random walks (agent on every kind of tile, in holes, on the goal)."""
    env = RandomFrozenLakeEnv(size=size, image_size=image_size)
    rng = np.random.default_rng(size * 1000 + image_size)
    frames = 0
    for episode in range(12):
        obs, _ = env.reset(seed=episode)
        for _ in range(12):
            assert np.array_equal(obs, resize_frame(env.lake.render(), image_size)), (episode, env.position)
            frames += 1
            obs, _, terminated, truncated, _ = env.step(int(rng.integers(4)))
            if terminated or truncated:
                assert np.array_equal(obs, resize_frame(env.lake.render(), image_size))
                break
    assert frames > 60


def test_frames_of_sizes_that_do_not_divide_are_drawn_afresh():
    from cerl_deploy.tasks.frozenlake.env import CellFrames

    assert not CellFrames(4, (256, 256), 100).usable and not CellFrames(4, (256, 256), 6 * 4 + 2).usable
    env = RandomFrozenLakeEnv(size=4, image_size=100)
    obs, _ = env.reset(seed=3)
    assert np.array_equal(obs, resize_frame(env.lake.render(), 100))


@pytest.mark.parametrize("size", [4, 8])
def test_a_transposed_map_answers_each_query_as_its_transpose_query(size):
    """What makes the transpose augmentation answer-preserving: the map mirrored over its main
    diagonal, the agent with it, answers each query as the original answers its
    TRANSPOSE_QUERIES partner; and its frame is the original frame transposed, but for the cells of
    the three sprites that are not symmetric (the elf, the start's stool, the goal's flag)."""
    from gymnasium.envs.toy_text.frozen_lake import generate_random_map

    table = RandomFrozenLakeEnv.TRANSPOSE_QUERIES
    vocabulary = list(RandomFrozenLakeEnv.ORACLE)
    assert sorted(table) == sorted(vocabulary) and all(table[table[q]] == q for q in vocabulary)
    env = RandomFrozenLakeEnv(size=size, image_size=64)
    env.reset(seed=0)
    rng = np.random.default_rng(size)
    swapped = 0
    for seed in range(40):
        desc = generate_random_map(size, p=0.8, seed=seed)
        free = [(r, c) for r in range(size) for c in range(size) if desc[r][c] != "H"]
        row, col = free[rng.integers(len(free))]
        env.set_map(desc)
        env.lake.s = row * size + col
        before, frame = {q: env.answer(q) for q in vocabulary}, env._observe().copy()
        env.set_map(["".join(desc[r][c] for r in range(size)) for c in range(size)])
        env.lake.s = col * size + row
        assert {q: env.answer(table[q]) for q in vocabulary} == before, (seed, row, col)
        differs = (np.abs(frame.transpose(1, 0, 2).astype(int) - env._observe()) > 40).any(axis=2)
        cell = 64 // size
        for r, c in ((col, row), (0, 0), (size - 1, size - 1)):  # the sprites of the elf, the stool and the goal
            differs[r * cell:(r + 1) * cell, c * cell:(c + 1) * cell] = False
        assert not differs.any(), seed
        swapped += before["Does moving RIGHT lead to a non-hole tile?"] != before["Does moving DOWN lead to a non-hole tile?"]
    assert swapped > 5  # the swap was exercised, not only queries that keep their answer
