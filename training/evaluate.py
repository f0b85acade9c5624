"""Greedy evaluation of a classifier on the fixed evaluation episodes, with the paper's metrics.

Episode ``i`` is reset with seed ``EVAL_SEED_BASE + i`` (the same list ``cerl-run`` uses). The
episodes are played by the one episode loop, :func:`cerl_deploy.tasks.episodes.run_episodes`: a
pool of envs plays them in parallel with one batched forward per step (:class:`TorchPolicy`);
each env takes the next episode of the list when its current one ends, so results do not depend on
the pool size. Decisions follow the runtime's rule (:func:`cerl_deploy.executor.greedy`).

Metrics: success rate (with its 95% Wilson interval in the final report); decision accuracy (agreement of the greedy decisions with the env's oracle
over the conditions the policy evaluated: the paper's metric when the oracle is the expert; NaN
when the oracle cannot answer every query of the tree, e.g. a custom tree labelled by a VLM);
distinct decision accuracy (the same over the distinct (image, query) pairs evaluated, each counted
once); mean return and length;
inference time per episode (model forward plus tree ticks, wall time divided by episodes: with a
pool of 1 this is the single-agent latency the paper reports).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from cerl_deploy.decision import Decision, TickLatency
from cerl_deploy.executor import Executor, greedy
from cerl_deploy.stats import successes_of, wilson_interval
from cerl_deploy.tasks import make_env
from cerl_deploy.tasks.episodes import EVAL_SEED_BASE, RunReport, run_episodes
from cerl_deploy.tree import TreeSpec
from training.device import device_of
from training.model import ConditionClassifier
from training.precision import inference_threads


@dataclass
class EvalResult:
    episodes: int
    success_rate: float
    decision_accuracy: float
    # A greedy policy in a deterministic env that makes a mistake facing a wall repeats it until the
    # time limit: on FrozenLake 4x4, DAgger's 5 stuck episodes held 937 of its 989 wrong decisions
    # (69% decision accuracy) while it agreed with the oracle on 94% of the distinct pairs it met.
    distinct_decision_accuracy: float
    mean_return: float
    mean_length: float
    inference_s_per_episode: float

    @classmethod
    def of(cls, report: RunReport) -> "EvalResult":
        """The metrics of a played :class:`RunReport` (NaN accuracies when nothing was graded)."""
        nan = float("nan")
        accuracy, distinct = report.decision_accuracy, report.distinct_decision_accuracy
        episodes = len(report.episodes)
        return cls(episodes, report.success_rate, nan if accuracy is None else accuracy,
                   nan if distinct is None else distinct, report.mean_return, report.mean_length,
                   report.decide_s / episodes)

    @property
    def success_interval(self) -> tuple[float, float]:
        """The 95% Wilson interval of ``success_rate`` over the ``episodes``."""
        return wilson_interval(successes_of(self.success_rate, self.episodes), self.episodes)

    def metrics(self, prefix: str = "eval/") -> dict[str, float]:
        return {f"{prefix}{k}": float(v) for k, v in vars(self).items()}


class TorchPolicy:
    """The classifier as a stepper of the episode loop: one forward per call for every image given
    (fp32 p(true), the ConditionModel contract), then the runtime's greedy tick on each row."""

    def __init__(self, model: Any, spec: TreeSpec):
        self.model = model
        self.executor = Executor(spec)

    def step(self, obs: np.ndarray) -> Decision:
        return self.step_batch(obs[None])[0]

    @torch.no_grad()
    def step_batch(self, images: np.ndarray) -> list[Decision]:
        t0 = time.perf_counter()
        probs = self.model.probs(torch.from_numpy(images).to(device_of(self.model))).cpu().numpy()
        t1 = time.perf_counter()
        results = self.executor.tick_rows(greedy(probs))
        t2 = time.perf_counter()
        latency = TickLatency(t0, t2 - t0, t1 - t0, t2 - t1, 0.0, 1, len(results))
        return [Decision(r.action, r, latency, probs[i]) for i, r in enumerate(results)]


@torch.no_grad()
@inference_threads()
def play(model: ConditionClassifier, spec: TreeSpec, task: str, image_size: int, episodes: int = 100,
         pool: int = 16, seed_base: int = EVAL_SEED_BASE) -> RunReport:
    """Greedy episodes in fp32 (the precision the exported model runs at) on a pool of envs; the
    decisions are graded against the oracle when it answers every query of the tree (as cerl-run)."""
    model.eval()
    envs = [make_env(task, image_size=image_size) for _ in range(max(1, min(pool, episodes)))]
    try:
        graded = all(q in envs[0].ORACLE for q in spec.vocabulary)
        return run_episodes(envs, spec, TorchPolicy(model, spec), episodes, seed_base, check_oracle=graded)
    finally:
        for env in envs:
            env.close()


def evaluate(model: ConditionClassifier, spec: TreeSpec, task: str, image_size: int, episodes: int = 100,
             pool: int = 16, seed_base: int = EVAL_SEED_BASE) -> EvalResult:
    """The metrics of :func:`play`."""
    return EvalResult.of(play(model, spec, task, image_size, episodes, pool, seed_base))
