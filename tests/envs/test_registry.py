"""The generic checks, run over every task in the registry (as gymnasium and minigrid test theirs).

For each entry of ``cerl_deploy.tasks.TASKS``: gymnasium's env checker passes without warnings,
the same seed gives the same trajectory, the task's tree only asks queries the oracle answers and
only emits actions the env has, observations are ``uint8`` frames of the requested size, the id is
registered, and the tree with its conditions answered by the oracle reaches the expected success
rate on the fixed evaluation episodes. What is particular to one env lives in its own test file.
"""

from __future__ import annotations

import importlib
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import cerl_deploy.tasks.make  # noqa: F401  (registers the gymnasium ids)
from cerl_deploy.tasks import TASKS, CerlEnv, Task, make_env
from cerl_deploy.executor import Executor
from cerl_deploy.tree import TreeSpec

EXAMPLE_TREES = Path(__file__).resolve().parents[2] / "examples" / "trees"
NAMES = list(TASKS)

# The fixed evaluation episodes: seeds 1_000_000 + i for i < EPISODES.
EPISODES = 100
EVAL_SEED = 1_000_000
# The share of those episodes the oracle-driven tree must win, (lowest, highest).
SUCCESS_RATE = {
    "numberline": (1.0, 1.0),
    "blackjack": (0.35, 0.50),  # the paper's tree is a good, not a perfect, blackjack strategy
    "ezpoints": (0.97, 1.0),
    "frozenlake-4x4": (1.0, 1.0),
    "frozenlake-8x8": (1.0, 1.0),
    "babyai-goto": (0.99, 1.0),
    "babyai-pickup": (0.99, 1.0),
}
# 8x8 episodes are longer and their frames 4x larger: about 5-6 s for the 100 episodes.
SLOW_ROLLOUTS = {"frozenlake-8x8"}

# Same seed, same trajectory: random actions for this many steps, long enough that every task
# crosses episode boundaries (a BabyAI episode lasts at most 64 steps).
DETERMINISM_STEPS = 200


def env_class(task: Task) -> type[CerlEnv]:
    """The class that the task's entry point names."""
    module, _, attr = task.entry_point.partition(":")
    return getattr(importlib.import_module(module), attr)


def tree(name: str) -> TreeSpec:
    return TreeSpec.load(TASKS[name].tree_file)


def assert_same(a: tuple, b: tuple) -> None:
    """Two ``reset`` or ``step`` results are equal, the frames pixel for pixel."""
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and np.array_equal(x, y)
        else:
            assert x == y


def play_tree(env: CerlEnv, spec: TreeSpec, executor: Executor, seed: int) -> dict:
    """One episode with the task's tree, its conditions answered by the oracle; returns the last info."""
    env.reset(seed=seed)
    while True:
        result = executor.tick(lambda qid: env.answer(spec.vocabulary[qid]))
        _, _, terminated, truncated, info = env.step(env.action_index(result.action))
        if terminated or truncated:
            return info


@pytest.mark.parametrize("made", ["by_name", "directly"])
@pytest.mark.parametrize("name", NAMES)
def test_check_env_passes_without_warnings(name, made):
    task = TASKS[name]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        if made == "by_name":
            env = make_env(name)
        else:
            env = env_class(task)(**dict(task.kwargs))
            # Without a spec gymnasium cannot try the other render modes, and says so.
            warnings.filterwarnings("ignore", message=r".*due to the environment not having a spec")
        check_env(env)


@pytest.mark.parametrize("name", NAMES)
def test_same_seed_same_trajectory(name):
    """Two envs stepped side by side with the same actions agree on obs, rewards, ends and infos.

    At an episode's end both reset: alternately with a new seed and without one (continuing the
    seeded generator, which must give a new but reproducible episode too).
    """
    a, b = make_env(name), make_env(name)
    actions = np.random.default_rng(0).integers(0, a.action_space.n, size=DETERMINISM_STEPS)
    assert_same(a.reset(seed=7), b.reset(seed=7))
    ends = 0
    for i, action in enumerate(actions):
        step = a.step(action)
        assert_same(step, b.step(action))
        if step[2] or step[3]:
            ends += 1
            seed = 100 + i if ends % 2 else None
            assert_same(a.reset(seed=seed), b.reset(seed=seed))
    assert ends >= 2  # both kinds of reset were compared


@pytest.mark.parametrize("name", NAMES)
def test_tree_queries_and_actions_are_known(name):
    spec, env = tree(name), make_env(name)
    assert spec.vocabulary and spec.actions
    assert set(spec.vocabulary) <= set(env.ORACLE)
    assert set(spec.actions) <= set(env.action_names)


@pytest.mark.parametrize("image_size", [64, 128])
@pytest.mark.parametrize("name", NAMES)
def test_observation_shape_and_dtype(name, image_size):
    env = make_env(name, image_size=image_size)
    obs, _ = env.reset(seed=1)
    frames = [obs]
    for action in range(env.action_space.n):  # every action once, resetting where an episode ends
        obs, _, terminated, truncated, _ = env.step(action)
        frames.append(obs)
        if terminated or truncated:
            frames.append(env.reset()[0])
    for obs in frames:
        assert obs.shape == (image_size, image_size, 3) and obs.dtype == np.uint8
        assert env.observation_space.contains(obs)


@pytest.mark.parametrize("name", NAMES)
def test_registered_and_made_by_name(name):
    task, cls = TASKS[name], env_class(TASKS[name])
    env = make_env(name, image_size=64)
    assert isinstance(env, cls) and env.image_size == 64
    assert isinstance(make_env(task.env_id), cls)
    wrapped = gym.make(task.env_id)  # with gymnasium's passive env checker
    assert wrapped.spec.id == task.env_id and isinstance(wrapped.unwrapped, cls)
    for key, value in task.kwargs:
        assert getattr(wrapped.unwrapped, key) == value
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        wrapped.reset(seed=0)
        wrapped.step(0)


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW_ROLLOUTS else n
                                  for n in NAMES])
def test_oracle_driven_tree_success_rate(name):
    lowest, highest = SUCCESS_RATE.get(name, (0.01, 1.0))  # a new task: its tree wins at least once
    spec, env = tree(name), make_env(name)
    executor = Executor(spec)
    wins = sum(play_tree(env, spec, executor, EVAL_SEED + i)["success"] for i in range(EPISODES))
    assert lowest <= wins / EPISODES <= highest


def example_copy(task: Task) -> Path:
    """``examples/trees/<folder>.json``, or ``<folder>_<tree>`` for a folder with several trees."""
    return EXAMPLE_TREES / (f"{task.folder}.json" if task.tree == "tree.json" else f"{task.folder}_{task.tree}")


def test_the_example_trees_are_byte_identical_copies_of_the_task_trees():
    """``examples/trees/`` holds copies for users to edit (of the seven paper tasks; a new task
    needs none); commands read the package's."""
    copies = {example_copy(t): t.tree_file for t in TASKS.values() if example_copy(t).exists()}
    assert set(copies) == set(EXAMPLE_TREES.glob("*.json")) and len(copies) == 6  # FrozenLake shares one
    for copy, original in copies.items():
        assert copy.read_bytes() == original.read_bytes(), f"{copy} differs from {original}"


@pytest.mark.parametrize("name", NAMES)
def test_every_task_folder_has_its_files(name):
    task = TASKS[name]
    assert task.tree_file.is_file() and task.file(task.prompt).is_file() and task.file("task.json").is_file()
    assert "{condition}" in task.prompt_template()
    assert env_class(task).__module__ == f"cerl_deploy.tasks.{task.folder}.env"
