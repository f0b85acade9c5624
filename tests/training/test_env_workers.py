"""cerl-train --env-workers N (issue 20, parallel envs): N processes, each stepping a group of the
envs, give exactly what the in-process SyncVectorEnv gives."""

from functools import partial

import gymnasium as gym
import numpy as np
import pytest

from cerl_deploy.tasks import make_env
from training.env_workers import EnvWorkerError, WorkerVectorEnv, merge_infos


def assert_same(a, b, path="$"):
    """Observations, rewards and (nested) vector infos equal, object arrays element by element."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and sorted(a) == sorted(b), f"{path}: keys {sorted(a)} != {sorted(b)}"
        for key in a:
            assert_same(a[key], b[key], f"{path}.{key}")
    elif isinstance(a, np.ndarray) and a.dtype == object:
        assert b.dtype == object and a.shape == b.shape, path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{path}[{i}]")
    elif isinstance(a, tuple):  # (obs, info) or (obs, rewards, terminated, truncated, info)
        assert isinstance(b, tuple) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{path}[{i}]")
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and np.array_equal(a, b), path
    else:
        assert a == b, path


@pytest.mark.parametrize("task, workers", [("frozenlake-4x4", 2), ("babyai-goto", 3)])
def test_workers_step_exactly_as_the_sync_vector_env(task, workers):
    env_fns = [partial(make_env, task, image_size=16) for _ in range(5)]  # 5 envs: groups of 3 + 2, or 2 + 2 + 1
    sync = gym.vector.SyncVectorEnv(env_fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    pooled = WorkerVectorEnv(env_fns, workers)
    try:
        assert pooled.observation_space == sync.observation_space and pooled.action_space == sync.action_space
        assert_same(pooled.reset(seed=7), sync.reset(seed=7))
        rng = np.random.default_rng(0)
        ended = np.zeros(5, dtype=int)
        for _ in range(150):
            actions = rng.integers(0, sync.single_action_space.n, size=5)
            step, expected = pooled.step(actions), sync.step(actions)
            assert_same(step, expected)
            ended += expected[2] | expected[3]
        assert (ended > 0).all()  # every env's episodes ended and were reset in its worker
    finally:
        pooled.close()
        sync.close()


def test_infos_of_groups_are_filled_where_a_group_lacks_a_key():
    left = {"success": np.array([True, False]), "_success": np.array([True, True]),
            "final_obs": np.array([None, "x"], dtype=object)}
    right = {"text": np.array(["a"], dtype=object), "_text": np.array([True])}
    merged = merge_infos([(left, 2), (right, 1)])
    assert merged["success"].tolist() == [True, False, False] and merged["_success"].tolist() == [True, True, False]
    assert merged["text"].tolist() == [None, None, "a"] and merged["_text"].tolist() == [False, False, True]
    assert merged["final_obs"].tolist() == [None, "x", None]


class Broken(gym.Env):
    observation_space = gym.spaces.Discrete(2)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return 0, {}

    def step(self, action):
        raise ValueError("the simulator lost its map")


def test_an_env_error_in_a_worker_names_the_worker_and_the_error():
    pooled = WorkerVectorEnv([Broken, Broken, Broken], 2)
    pooled.reset(seed=0)
    with pytest.raises(EnvWorkerError, match=r"env worker 0: ValueError: the simulator lost its map \(.*test_env_"):
        pooled.step(np.zeros(3, dtype=np.int64))
    with pytest.raises(ValueError, match="workers must be from 1 to the number of envs"):
        WorkerVectorEnv([Broken], 2)
