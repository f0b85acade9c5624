"""Buying expert labels: expert-driven episodes for BC, and DAgger with a fixed budget.

Both roll the tree out one tick at a time in single envs (the expert's answers steer the traversal,
so a tick's queries are only known one after the other) and buy every label through a
:class:`~training.experts.LabelingSession`, which commits it to the label store before use.

Training episodes draw their seeds from ``[0, EVAL_SEED_BASE)``, so they never replay an
evaluation episode. A re-run with the same seed replays the same episodes, finds their labels in
the store and pays nothing: that is how ``--resume`` avoids buying twice.

Stopping: collection ends when the budget is spent. A task can have fewer distinct
(image, query) pairs than the budget (NumberLine has 30 states): collection then also ends after
``max_idle_episodes`` consecutive episodes that bought nothing new, and says so.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from cerl_deploy.envs import make_env
from cerl_deploy.episodes import EVAL_SEED_BASE
from cerl_deploy.executor import Executor
from cerl_deploy.tree import TreeSpec
from training.experts import BudgetExhausted, LabelingSession, LabelRequest
from training.label_store import LabelStore
from training.model import ConditionClassifier
from training.precision import inference_threads
from training.supervised import LabeledPairs, SupervisedConfig, fit_supervised


class _QuotaReached(Exception):
    """Internal: the labels allowed for this phase are bought; end the episode here."""


@dataclass
class CollectStats:
    """What a labelling phase did."""

    episodes: int = 0
    successful_episodes: int = 0
    env_steps: int = 0
    labels_bought: int = 0
    pairs_kept: int = 0
    stopped_idle: bool = False
    per_iteration: list[dict] = field(default_factory=list)


class _EpisodeLabeler:
    """Labels the queries of one episode, remembering the (image, query id, label) rows."""

    def __init__(self, env, session: LabelingSession, vocabulary: tuple[str, ...], episode: int, limit: int):
        self.env, self.session, self.vocabulary, self.episode = env, session, vocabulary, episode
        self.limit = limit  # session.spent may not exceed this within the phase
        self.rows: list[tuple[np.ndarray, int, bool]] = []

    def label(self, obs: np.ndarray, query_id: int, step: int) -> bool:
        request = LabelRequest.from_env(self.env, obs, self.vocabulary[query_id], episode=self.episode, step=step)
        if self.session.spent >= self.limit and self.session.cost([request]) > 0:
            raise _QuotaReached
        try:
            label = self.session.label([request])[0]
        except BudgetExhausted:
            raise _QuotaReached from None
        self.rows.append((obs, query_id, label))
        return label

    def pairs(self) -> LabeledPairs:
        return LabeledPairs(np.stack([r[0] for r in self.rows]), np.array([r[1] for r in self.rows], dtype=np.int64),
                            np.array([r[2] for r in self.rows], dtype=bool))


def _episode_seeds(seed: int):
    rng = np.random.default_rng([seed, 0xBC])
    while True:
        yield int(rng.integers(0, EVAL_SEED_BASE))


def collect_expert_episodes(task: str, spec: TreeSpec, session: LabelingSession, image_size: int, seed: int,
                            max_idle_episodes: int = 50) -> tuple[LabeledPairs | None, CollectStats]:
    """BC data: expert-driven episodes until the budget is spent; only successful episodes are kept.

    Ends at the first label the budget cannot pay for, or after ``max_idle_episodes`` episodes in a
    row that asked nothing new. Labels found in the store are free, so a re-run replays for free.
    """
    env = make_env(task, image_size=image_size)
    executor = Executor(spec)
    action_index = {label: env.action_index(label) for label in spec.actions}
    stats, kept, idle, seen = CollectStats(), [], 0, set()
    for episode, episode_seed in enumerate(_episode_seeds(seed)):
        if idle >= max_idle_episodes:
            stats.stopped_idle = True
            break
        spent_before = session.spent
        labeler = _EpisodeLabeler(env, session, spec.vocabulary, episode, limit=session.budget)
        obs, info = env.reset(seed=episode_seed)
        done, step, out_of_budget = False, 0, False
        try:
            while not done:
                result = executor.tick(lambda q, obs=obs, step=step: labeler.label(obs, q, step))
                obs, _, terminated, truncated, info = env.step(action_index[result.action])
                done, step = terminated or truncated, step + 1
        except _QuotaReached:
            out_of_budget = True
        stats.episodes += 1
        stats.env_steps += step
        stats.labels_bought += session.spent - spent_before
        new = {(LabelStore.image_key(img), q) for img, q, _ in labeler.rows} - seen
        seen |= new
        idle = 0 if new else idle + 1
        if done and info.get("success") and labeler.rows:
            stats.successful_episodes += 1
            kept.append(labeler.pairs())
        if out_of_budget:
            break
    pairs = LabeledPairs.concat(kept) if kept else None
    stats.pairs_kept = len(pairs) if pairs is not None else 0
    return pairs, stats


@dataclass(frozen=True)
class DaggerConfig:
    """DAgger with a fixed label budget (the paper's Algorithm 2)."""

    quota: int = 100
    """Labels bought per iteration (the last iteration gets what remains)."""
    beta0: float = 1.0
    """Initial probability that the expert, not the learner, acts at a tick."""
    alpha: float = 0.95
    """Decay: beta_i = min(1, beta0 * alpha**i)."""


def dagger_beta(cfg: DaggerConfig, iteration: int) -> float:
    return min(1.0, cfg.beta0 * cfg.alpha ** iteration)


@torch.no_grad()
def _learner_decisions(model: ConditionClassifier, obs: np.ndarray) -> np.ndarray:
    model.eval()
    logits = model(torch.from_numpy(obs[None]))[0]
    return (logits[:, 1] >= logits[:, 0]).numpy()


def run_dagger(model: ConditionClassifier, task: str, spec: TreeSpec, session: LabelingSession, cfg: DaggerConfig,
               sup_cfg: SupervisedConfig, image_size: int, seed: int, precision: str,
               max_idle_episodes: int = 50, on_iteration=None,
               initial: LabeledPairs | None = None) -> tuple[LabeledPairs | None, CollectStats]:
    """Roll out the beta-mixture, label every visited query, refit on the aggregate; spend the budget.

    ``initial`` is what earlier iterations aggregated (DAgger keeps every label it bought, so a
    resumed run passes the store's contents); the iteration count restarts at ``spent // quota``.
    """
    env = make_env(task, image_size=image_size)
    executor = Executor(spec)
    action_index = {label: env.action_index(label) for label in spec.actions}
    rng = np.random.default_rng([seed, 0xDA])
    seeds = _episode_seeds(seed + 1)
    stats, aggregate, idle, episode = CollectStats(), [initial] if initial is not None else [], 0, 0
    iteration = session.spent // max(1, cfg.quota)
    while session.remaining > 0 and idle < max_idle_episodes:
        beta = dagger_beta(cfg, iteration)
        limit = session.spent + min(cfg.quota, session.remaining)
        while session.spent < limit and idle < max_idle_episodes:
            spent_before = session.spent
            labeler = _EpisodeLabeler(env, session, spec.vocabulary, episode, limit)
            steps = _dagger_episode(env, executor, action_index, labeler, model, rng, beta, next(seeds), precision)
            episode += 1
            stats.episodes += 1
            stats.env_steps += steps
            idle = idle + 1 if session.spent == spent_before else 0
            if labeler.rows:
                aggregate.append(labeler.pairs())  # unlike BC, every episode is kept
        fit = fit_supervised(model, LabeledPairs.concat(aggregate), sup_cfg, rng, precision) if aggregate else None
        record = {"iteration": iteration, "beta": beta, "labels_spent": session.spent,
                  "pairs": sum(len(p) for p in aggregate), "val_accuracy": fit.val_accuracy if fit else float("nan")}
        stats.per_iteration.append(record)
        if on_iteration is not None:
            on_iteration(record)
        iteration += 1
    stats.labels_bought = session.spent
    stats.stopped_idle = session.remaining > 0
    pairs = LabeledPairs.concat(aggregate) if aggregate else None
    stats.pairs_kept = len(pairs) if pairs is not None else 0
    return pairs, stats


@inference_threads()
def _dagger_episode(env, executor, action_index, labeler: _EpisodeLabeler, model, rng, beta: float,
                    episode_seed: int, precision: str) -> int:
    """One mixture episode; returns its env steps. Each tick, the expert acts with probability beta."""
    obs, _ = env.reset(seed=episode_seed)
    done, step = False, 0
    try:
        while not done:
            if rng.random() < beta:  # the expert's answers drive this tick
                result = executor.tick(lambda q, obs=obs, step=step: labeler.label(obs, q, step))
            else:  # the learner drives; the expert labels every query it visited
                result = executor.tick(_learner_decisions(model, obs).__getitem__)
                for v in result.visits:
                    labeler.label(obs, v.query_id, step)
            obs, _, terminated, truncated, _ = env.step(action_index[result.action])
            done, step = terminated or truncated, step + 1
    except _QuotaReached:
        pass
    return step


