"""Greedy episodes of a tree on a built-in env, with per-tick latency split into its parts.

Evaluation episodes are a fixed list: episode ``i`` is reset with seed ``EVAL_SEED_BASE + i``.
Training never draws seeds from ``[EVAL_SEED_BASE, EVAL_SEED_BASE + 10**6)``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from cerl_deploy.envs.base import CerlEnv
from cerl_deploy.executor import Decide, Executor, TickResult
from cerl_deploy.profiling import LatencyLog
from cerl_deploy.tree import TreeSpec

EVAL_SEED_BASE = 1_000_000


class Answerer(Protocol):
    """Answers the conditions of one tick. ``begin_tick`` may do the batched work (a model call)."""

    name: str

    def begin_tick(self, obs: np.ndarray) -> Decide: ...


class OracleAnswerer:
    """The env's ground-truth oracle answers every condition (the expert mode of ``cerl-run``)."""

    name = "oracle"

    def __init__(self, env: CerlEnv, spec: TreeSpec):
        self._env = env
        self._vocabulary = spec.vocabulary

    def begin_tick(self, obs: np.ndarray) -> Decide:
        env, vocabulary = self._env, self._vocabulary
        return lambda query_id: env.answer(vocabulary[query_id])


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    episode_return: float
    length: int
    conditions: int


@dataclass
class RunReport:
    """Aggregates over the episodes, and the latency summaries (ms) per tick segment."""

    episodes: list[EpisodeResult] = field(default_factory=list)
    latency: LatencyLog = field(default_factory=LatencyLog)

    @property
    def success_rate(self) -> float:
        return float(np.mean([e.success for e in self.episodes]))

    @property
    def mean_return(self) -> float:
        return float(np.mean([e.episode_return for e in self.episodes]))

    @property
    def mean_length(self) -> float:
        return float(np.mean([e.length for e in self.episodes]))

    @property
    def conditions_per_tick(self) -> float:
        return sum(e.conditions for e in self.episodes) / max(1, sum(e.length for e in self.episodes))

    def to_dict(self) -> dict[str, Any]:
        return {
            "episodes": len(self.episodes),
            "success_rate": self.success_rate,
            "mean_return": self.mean_return,
            "mean_length": self.mean_length,
            "conditions_per_tick": self.conditions_per_tick,
            "latency_ms": self.latency.summary(),
            "per_episode": [vars(e) for e in self.episodes],
        }


def run_episodes(env: CerlEnv, spec: TreeSpec, answerer: Answerer, episodes: int,
                 seed_base: int = EVAL_SEED_BASE, executor: Executor | None = None) -> RunReport:
    """Play ``episodes`` greedy episodes; the tree's actions go to the env by label."""
    executor = executor or Executor(spec)
    action_index = {label: env.action_index(label) for label in spec.actions}
    report = RunReport()
    for i in range(episodes):
        obs, _ = env.reset(seed=seed_base + i)
        done, total, length, conditions, info = False, 0.0, 0, 0, {}
        while not done:
            result, obs, reward, done, info = _timed_step(env, executor, answerer, obs, action_index, report.latency)
            total += reward
            length += 1
            conditions += len(result.visits)
        report.episodes.append(EpisodeResult(seed_base + i, bool(info.get("success")), total, length, conditions))
    return report


def _timed_step(env, executor, answerer, obs, action_index, latency: LatencyLog):
    """One tick and one env step, timed as: conditions (answering), tree (the rest), env step."""
    answering = 0.0
    t0 = time.perf_counter()
    decide = answerer.begin_tick(obs)
    t1 = time.perf_counter()

    def timed_decide(query_id: int) -> bool:
        nonlocal answering
        s = time.perf_counter()
        answer = decide(query_id)
        answering += time.perf_counter() - s
        return answer

    result: TickResult = executor.tick(timed_decide)
    t2 = time.perf_counter()
    obs, reward, terminated, truncated, info = env.step(action_index[result.action])
    t3 = time.perf_counter()
    latency.add(tick=t2 - t0, conditions=(t1 - t0) + answering, tree=(t2 - t1) - answering, env_step=t3 - t2)
    return result, obs, reward, terminated or truncated, info
