"""Greedy evaluation of a classifier on the fixed evaluation episodes, with the paper's metrics.

Episode ``i`` is reset with seed ``EVAL_SEED_BASE + i`` (the same list ``cerl-run`` uses). A pool
of envs plays them in parallel with one batched forward per step; each env takes the next episode
of the list when its current one ends, so results do not depend on the pool size.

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

import numpy as np
import torch

from cerl_deploy.stats import successes_of, wilson_interval
from cerl_deploy.tasks import make_env
from cerl_deploy.tasks.episodes import EVAL_SEED_BASE, DecisionGrader, image_digest
from cerl_deploy.tree import TreeSpec
from training.device import device_of
from training.model import ConditionClassifier
from training.precision import inference_threads
from training.rollout import TreeDriver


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

    @property
    def success_interval(self) -> tuple[float, float]:
        """The 95% Wilson interval of ``success_rate`` over the ``episodes``."""
        return wilson_interval(successes_of(self.success_rate, self.episodes), self.episodes)

    def metrics(self, prefix: str = "eval/") -> dict[str, float]:
        return {f"{prefix}{k}": float(v) for k, v in vars(self).items()}


@torch.no_grad()
@inference_threads()
def evaluate(model: ConditionClassifier, spec: TreeSpec, task: str, image_size: int, episodes: int = 100,
             pool: int = 16, seed_base: int = EVAL_SEED_BASE) -> EvalResult:
    """Greedy (p >= 0.5) episodes in fp32, the precision the exported model runs at."""
    model.eval()
    pool = max(1, min(pool, episodes))
    envs = [make_env(task, image_size=image_size) for _ in range(pool)]
    driver = TreeDriver(spec, envs[0], pool)
    vocabulary = spec.vocabulary
    graded = all(q in envs[0].ORACLE for q in vocabulary)  # as cerl-run: all or no decisions graded
    grader = DecisionGrader(vocabulary)
    obs = [None] * pool
    episode_of = [-1] * pool
    next_episode = 0
    successes, returns, lengths = [], [], []
    running_return, running_length = np.zeros(pool), np.zeros(pool, dtype=np.int64)
    inference = 0.0

    def start(slot: int) -> None:
        nonlocal next_episode
        obs[slot], _ = envs[slot].reset(seed=seed_base + next_episode)
        episode_of[slot] = next_episode
        running_return[slot], running_length[slot] = 0.0, 0
        next_episode += 1

    for slot in range(pool):
        start(slot)
    while True:
        active = [s for s in range(pool) if episode_of[s] >= 0]
        if not active:
            break
        t0 = time.perf_counter()
        logits = model(torch.from_numpy(np.stack([obs[s] for s in active])).to(device_of(model)))
        decisions = (logits[..., 1] >= logits[..., 0]).cpu().numpy()
        results = [driver.executors[s].tick_row(row) for s, row in zip(active, decisions)]
        inference += time.perf_counter() - t0
        for s, result in zip(active, results):
            env = envs[s]
            if graded:
                grader.grade(env, obs[s], result.visits)
            obs[s], reward, terminated, truncated, info = env.step(driver.action_index[result.action])
            running_return[s] += reward
            running_length[s] += 1
            if terminated or truncated:
                successes.append(bool(info["success"]))
                returns.append(float(running_return[s]))
                lengths.append(int(running_length[s]))
                episode_of[s] = -1
                if next_episode < episodes:
                    start(s)
    return EvalResult(episodes, float(np.mean(successes)), grader.accuracy, grader.distinct_accuracy,
                      float(np.mean(returns)),
                      float(np.mean(lengths)), inference / episodes)
