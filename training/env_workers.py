"""Training envs in a chosen number of worker processes (``cerl-train --env-workers N``).

gymnasium's AsyncVectorEnv runs one process per env; on a machine with fewer cores than envs that
costs more in pipe round trips than it saves. :class:`WorkerVectorEnv` runs ``N`` processes, each
stepping a contiguous group of the envs with a SyncVectorEnv (SAME_STEP autoreset), and joins their
results in env order. Env ``i`` is reset with ``seed + i`` as in the other vector envs, so the
number of workers never changes the episodes.
"""

from __future__ import annotations

import multiprocessing
import traceback
from typing import Any, Callable, Sequence

import gymnasium as gym
import numpy as np
from gymnasium.vector.utils import CloudpickleWrapper, batch_space


class EnvWorkerError(RuntimeError):
    """An env raised in a worker process, or the process died."""


class WorkerVectorEnv(gym.vector.VectorEnv):
    """``len(env_fns)`` envs stepped in ``workers`` processes (the first groups one env larger when
    they do not divide evenly); the same observations, rewards and infos as a SyncVectorEnv."""

    def __init__(self, env_fns: Sequence[Callable[[], gym.Env]], workers: int, context: str = "forkserver"):
        if not 1 <= workers <= len(env_fns):
            raise ValueError(f"workers must be from 1 to the number of envs ({len(env_fns)}), got {workers}")
        self.env_fns = list(env_fns)
        self.num_envs = len(env_fns)
        env = env_fns[0]()  # the spaces and metadata, from one env built here
        self.single_observation_space, self.single_action_space = env.observation_space, env.action_space
        self.metadata = {**env.metadata, "autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}
        self.render_mode = None
        env.close()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.groups = np.array_split(np.arange(self.num_envs), workers)
        ctx = multiprocessing.get_context(context)
        self._pipes, self._processes = [], []
        for group in self.groups:
            parent, child = ctx.Pipe()
            process = ctx.Process(target=_worker, args=(child, CloudpickleWrapper([self.env_fns[i] for i in group])),
                                  daemon=True)
            process.start()
            child.close()
            self._pipes.append(parent)
            self._processes.append(process)
        self._receive_all()  # each worker built its envs (or says why not)

    def reset(self, *, seed: int | Sequence[int | None] | None = None, options: dict | None = None):
        if seed is None or isinstance(seed, int):
            seeds = [None if seed is None else seed + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"{len(seeds)} seeds for {self.num_envs} envs")
        for pipe, group in zip(self._pipes, self.groups):
            pipe.send(("reset", ([seeds[i] for i in group], options)))
        results = self._receive_all()
        return np.concatenate([obs for obs, _ in results]), merge_infos([(info, len(g)) for (_, info), g in
                                                                         zip(results, self.groups)])

    def step(self, actions):
        actions = np.asarray(actions)
        for pipe, group in zip(self._pipes, self.groups):
            pipe.send(("step", actions[group[0]:group[-1] + 1]))
        results = self._receive_all()
        obs, rewards, terminated, truncated, infos = zip(*results)
        return (np.concatenate(obs), np.concatenate(rewards), np.concatenate(terminated), np.concatenate(truncated),
                merge_infos([(info, len(g)) for info, g in zip(infos, self.groups)]))

    def _receive_all(self) -> list[Any]:
        results, errors = [], []
        for index, pipe in enumerate(self._pipes):
            try:
                status, payload = pipe.recv()
            except (EOFError, OSError):
                status, payload = "error", f"the process exited (exit code {self._processes[index].exitcode})"
            if status == "error":
                errors.append(f"env worker {index}: {payload}")
            results.append(payload)
        if errors:
            self.close()
            raise EnvWorkerError("; ".join(errors))
        return results

    def close_extras(self, **kwargs) -> None:
        for pipe in self._pipes:
            try:
                pipe.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for process in self._processes:
            process.join(timeout=5)
            if process.is_alive():
                process.terminate()
        for pipe in self._pipes:
            pipe.close()
        self._pipes, self._processes = [], []


def merge_infos(parts: list[tuple[dict, int]]) -> dict:
    """The vector infos of consecutive env groups as one: every key's arrays joined in env order,
    a group that lacks a key filled as gymnasium fills an env that lacks it (zeros, False, None)."""
    merged = {}
    for key in dict.fromkeys(k for info, _ in parts for k in info):
        sample = next(info[key] for info, _ in parts if key in info)
        if isinstance(sample, dict):
            merged[key] = merge_infos([(info.get(key, {}), size) for info, size in parts])
        else:
            merged[key] = np.concatenate([np.asarray(info[key]) if key in info else _blank(sample, size)
                                          for info, size in parts])
    return merged


def _blank(sample, size: int) -> np.ndarray:
    sample = np.asarray(sample)
    if sample.dtype == object:
        return np.full((size, *sample.shape[1:]), None, dtype=object)
    return np.zeros((size, *sample.shape[1:]), dtype=sample.dtype)


def _worker(pipe, env_fns: CloudpickleWrapper) -> None:
    vec = None
    try:
        vec = gym.vector.SyncVectorEnv(env_fns.fn, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
        pipe.send(("ok", None))
        while True:
            command, payload = pipe.recv()
            if command == "close":
                break
            if command == "reset":
                seeds, options = payload
                pipe.send(("ok", vec.reset(seed=seeds, options=options)))
            else:
                pipe.send(("ok", vec.step(payload)))
    except KeyboardInterrupt:  # Ctrl-C reaches the whole process group: the trainer handles it
        pass
    except EOFError:  # the trainer went away
        pass
    except Exception as exc:  # noqa: BLE001 (the env's own errors, sent back with where they came from)
        where = traceback.extract_tb(exc.__traceback__)[-1]
        pipe.send(("error", f"{type(exc).__name__}: {exc} ({where.filename}:{where.lineno})"))
    finally:
        if vec is not None:
            vec.close()
        pipe.close()
