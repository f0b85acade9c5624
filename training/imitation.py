"""Buying expert labels: expert-driven episodes for BC, and DAgger with a fixed budget.

The expert's answers steer the traversal, so a tick's queries are only known one after the
other. BC's expert-driven episodes can run several in lockstep to hand a concurrent expert (a VLM)
one batch per round; DAgger rolls out one episode at a time. Every label is bought through a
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

from cerl_deploy.tasks import make_env
from cerl_deploy.tasks.episodes import training_episode_seeds
from cerl_deploy.executor import Executor, TickResult
from cerl_deploy.tree import TreeSpec
from cerl_deploy.experts.base import LabelRequest
from training.device import device_of
from training.experts import BudgetExhausted, LabelingSession
from training.label_store import LabelStore
from training.model import ConditionClassifier
from training.precision import inference_threads
from training.supervised import GrowingSplit, LabeledPairs, SupervisedConfig, fit_supervised


EXPLORE_STREAM = 0xDA27
"""Second seed word of an expert episode's exploration draws (``--bc-explore``), beside its env seed."""


class _QuotaReached(Exception):
    """Internal: the labels allowed for this phase are bought; end the episode here."""


@dataclass
class CollectStats:
    """What a labelling phase did."""

    episodes: int = 0
    successful_episodes: int = 0
    env_steps: int = 0
    labels_bought: int = 0  # by this call (a resumed run found the others in the store)
    pairs_kept: int = 0
    stopped_idle: bool = False
    per_iteration: list[dict] = field(default_factory=list)


class _EpisodeLabeler:
    """Labels the queries of one episode, remembering the (image, query id, label) rows."""

    def __init__(self, env, session: LabelingSession, vocabulary: tuple[str, ...], episode: int, limit: int,
                 once: bool = False):
        self.env, self.session, self.vocabulary, self.episode = env, session, vocabulary, episode
        self.limit = limit  # session.spent may not exceed this within the phase
        self.rows: list[tuple[np.ndarray, int, bool]] = []
        self.seen: set[tuple[bytes, int]] | None = set() if once else None  # (image, query) pairs kept so far

    def label(self, obs: np.ndarray, query_id: int, step: int) -> bool:
        request = LabelRequest.from_env(self.env, obs, self.vocabulary[query_id], episode=self.episode, step=step)
        if self.session.spent >= self.limit and self.session.cost([request]) > 0:
            raise _QuotaReached
        try:
            label = self.session.label([request])[0]
        except BudgetExhausted:
            raise _QuotaReached from None
        if self._keeps(obs, query_id):
            self.rows.append((obs, query_id, label))
        return label

    def _keeps(self, obs: np.ndarray, query_id: int) -> bool:
        if self.seen is None:
            return True
        key = (obs.tobytes(), query_id)
        if key in self.seen:
            return False
        self.seen.add(key)
        return True

    def pairs(self) -> LabeledPairs:
        return LabeledPairs.from_rows(self.rows)


class _Unanswered(Exception):
    """Internal: a tick reached a condition whose label is not bought yet."""

    def __init__(self, query_id: int):
        self.query_id = query_id


class _ExpertEpisode:
    """One env playing expert-driven episodes; a tick is replayed until every label it needs is known."""

    def __init__(self, task: str, spec: TreeSpec, image_size: int, label_all: bool = False, explore: float = 0.0,
                 unvisited: float = 0.0):
        self.env = make_env(task, image_size=image_size)
        self.executor = Executor(spec)
        self.vocabulary = spec.vocabulary
        self.label_all = label_all  # every query of the vocabulary on each state, not only the visited ones
        self.explore = explore  # probability of a random action of the tree's instead of the expert's
        self.unvisited = unvisited  # probability of labelling a query the traversal did not visit
        self.tree_actions = sorted({self.env.action_index(label) for label in spec.actions})

    def start(self, episode: int, seed: int) -> None:
        self.episode, self.step, self.done, self.success = episode, 0, False, False
        self.obs, _ = self.env.reset(seed=seed)
        self.rng = np.random.default_rng([seed, EXPLORE_STREAM])  # the episode's seed: replays draw the same
        self.answers: dict[int, bool] = {}  # labels of this step's queries so far
        self.extra: list[int] | None = None  # this step's unvisited queries drawn for a label (``unvisited``)
        self.rows: list[tuple[np.ndarray, int, bool]] = []  # one per visited condition, in order

    def _answer(self, query_id: int) -> bool:
        if query_id not in self.answers:
            raise _Unanswered(query_id)
        return self.answers[query_id]

    def request(self, query_id: int) -> LabelRequest:
        return LabelRequest.from_env(self.env, self.obs, self.vocabulary[query_id], episode=self.episode, step=self.step)

    def advance(self, action_index: dict[str, int]) -> int | None:
        """Tick and act until the episode ends (``None``) or a tick needs a label not known yet (its query id)."""
        while not self.done:
            if self.label_all:
                unlabelled = [q for q in range(len(self.vocabulary)) if q not in self.answers]
                if unlabelled:
                    return unlabelled[0]
            try:
                result = self.executor.tick(self._answer)
            except _Unanswered as missing:
                return missing.query_id
            extra = self._extra_queries(result)
            unlabelled = [q for q in extra if q not in self.answers]
            if unlabelled:
                return unlabelled[0]
            if self.label_all:
                self.rows += [(self.obs, q, label) for q, label in sorted(self.answers.items())]
            else:
                self.rows += [(self.obs, v.query_id, v.decision) for v in result.visits]
                self.rows += [(self.obs, q, self.answers[q]) for q in extra]
            action = action_index[result.action]
            if self.explore and self.rng.random() < self.explore:
                action = int(self.rng.choice(self.tree_actions))
            self.obs, _, terminated, truncated, info = self.env.step(action)
            self.answers, self.extra, self.step = {}, None, self.step + 1
            self.done, self.success = terminated or truncated, bool(info.get("success"))
        return None

    def _extra_queries(self, result: TickResult) -> list[int]:
        """The queries this step labels besides the visited ones: each unvisited query with probability
        ``unvisited``, drawn once per step from the episode's stream (the tick's replays keep them)."""
        if not self.unvisited or self.label_all:
            return []
        if self.extra is None:
            visited = {v.query_id for v in result.visits}
            self.extra = [q for q in range(len(self.vocabulary))
                          if q not in visited and self.rng.random() < self.unvisited]
        return self.extra

    def pairs(self) -> LabeledPairs:
        return LabeledPairs.from_rows(self.rows)


def _episodes_at_once(parallel: int, left: int, asked: int, finished: int) -> int:
    """How many expert episodes may run together, ``left`` labels from the end of the budget.

    An episode cut by the end of the budget is thrown away, so the episodes running when the
    budget ends waste what they bought. The first episode runs alone (it measures how many
    distinct labels an episode asks for); after it, as many run as ``left`` can finish, up to
    ``parallel``. ``left`` and ``asked`` count the distinct pairs asked for, bought or found in the
    store, so a replay over a filled store runs the same episodes side by side as the first run.
    """
    if finished == 0:
        return 1
    per_episode = asked / finished  # counts the labels of running episodes too: errs towards fewer
    return parallel if per_episode == 0 else max(1, min(parallel, int(left // per_episode)))


def collect_expert_episodes(task: str, spec: TreeSpec, session: LabelingSession, image_size: int, seed: int,
                            max_idle_episodes: int = 50, parallel: int = 1, label_all: bool = False,
                            explore: float = 0.0, unvisited: float = 0.0) -> tuple[LabeledPairs | None, CollectStats]:
    """BC data: expert-driven episodes until the budget is spent; only successful episodes are kept.

    ``label_all``: the expert answers every query of the tree on each state the traversal passes
    through, not only the ones it visits (each answer is a label of the budget): the queries the
    expert's own path rarely reaches, and their rare answers, are then labelled too, on fewer states.
    ``unvisited``: each query the traversal does not visit on a state is labelled with this
    probability (1 is ``label_all``), so those answers cost a share of the budget instead of most of it.

    ``explore``: at each step, with this probability, the env takes a random action of the tree's
    instead of the expert's (DART-style noise injection, Laskey et al. 2017). The labels stay the
    expert's answers on the states reached, which now include the states next to its path that a
    learner drifts into (facing a wall, turned away from the target). An episode's failure is then
    the noise's, not the expert's, so every episode is kept.

    Up to ``parallel`` episodes run in lockstep, so that an expert answering concurrently (a VLM)
    gets their pending queries in one call: each round, every episode plays until a tick reaches a
    condition without a label, those requests are bought together, and the ticks are replayed
    with the new labels (py_trees replays a tick in tens of microseconds; a VLM label takes about
    a second). Fewer run near the end of the budget (:func:`_episodes_at_once`); with
    ``parallel=1`` this is one episode after the other. Episode ``i`` always gets the ``i``-th
    training seed, so a re-run replays the same episodes and finds their labels in the store.

    Ends at the first label the budget cannot pay for (the episodes still running are dropped), or
    after ``max_idle_episodes`` finished episodes in a row that asked nothing new.
    """
    seeds = training_episode_seeds(seed)
    players = [_ExpertEpisode(task, spec, image_size, label_all, explore, unvisited) for _ in range(max(1, parallel))]
    action_index = {label: players[0].env.action_index(label) for label in spec.actions}
    stats, kept, idle, seen, spent_before = CollectStats(), [], 0, set(), session.spent
    asked: set[tuple[str, int]] = set()  # distinct (image, query) pairs asked for so far
    running: list[_ExpertEpisode] = []
    started = 0

    def fill() -> None:  # start episodes in the free players, as many as the budget allows
        nonlocal started
        allowed = _episodes_at_once(len(players), session.budget - len(asked), len(asked), stats.episodes)
        for player in [p for p in players if p not in running][:max(0, allowed - len(running))]:
            player.start(started, next(seeds))
            running.append(player)
            started += 1

    fill()
    while running:
        pending: list[tuple[_ExpertEpisode, int]] = []
        for player in list(running):
            missing = player.advance(action_index)
            if missing is not None:
                pending.append((player, missing))
                continue
            running.remove(player)  # its episode ended
            stats.episodes += 1
            stats.env_steps += player.step
            new = {(LabelStore.image_key(img), q) for img, q, _ in player.rows} - seen
            seen |= new
            idle = 0 if new else idle + 1
            if player.success:
                stats.successful_episodes += 1
            if (player.success or explore) and player.rows:
                kept.append(player.pairs())
        if idle >= max_idle_episodes:
            stats.stopped_idle = True
            break
        if pending:
            asked.update((LabelStore.image_key(player.obs), q) for player, q in pending)
            labels = session.try_label([player.request(q) for player, q in pending])
            if any(label is None for label in labels):  # the budget is spent
                stats.episodes += len(running)
                stats.env_steps += sum(p.step for p in running)
                break
            for (player, query_id), label in zip(pending, labels):
                player.answers[query_id] = label
        fill()
    stats.labels_bought = session.spent - spent_before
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
    repeats: str = "keep"
    """``keep``: every labelled visit joins the aggregate (Algorithm 2); ``once``: an (image, query) pair
    joins it once per episode, so a learner stuck on one state until the step limit adds it once."""


DAGGER_REPEATS = ("keep", "once")


def dagger_beta(cfg: DaggerConfig, iteration: int) -> float:
    return min(1.0, cfg.beta0 * cfg.alpha ** iteration)


@torch.no_grad()
def learner_probs(model: ConditionClassifier, obs: np.ndarray) -> np.ndarray:
    """The learner's p(true) for every query on one observation (fp32, as deployed)."""
    model.eval()
    return model.probs(torch.from_numpy(obs[None]).to(device_of(model)))[0].cpu().numpy()


def run_dagger(model: ConditionClassifier, task: str, spec: TreeSpec, session: LabelingSession, cfg: DaggerConfig,
               sup_cfg: SupervisedConfig, image_size: int, seed: int, precision: str,
               max_idle_episodes: int = 50, on_iteration=None,
               initial: LabeledPairs | None = None) -> tuple[LabeledPairs | None, CollectStats]:
    """Roll out the beta-mixture, label every visited query, refit on the aggregate; spend the budget.

    ``initial`` is what earlier iterations aggregated (DAgger keeps every label it bought, so a
    resumed run passes the store's contents): the learner is refit on it first, and the iteration
    count restarts at ``spent // quota``.
    """
    env = make_env(task, image_size=image_size)
    executor = Executor(spec)
    action_index = {label: env.action_index(label) for label in spec.actions}
    rng = np.random.default_rng([seed, 0xDA])
    seeds = training_episode_seeds(seed + 1)
    stats, aggregate, idle, episode = CollectStats(), [initial] if initial is not None else [], 0, 0
    split = GrowingSplit()  # one for all iterations: a validation row is never trained on later
    iteration, spent_at_start = session.spent // max(1, cfg.quota), session.spent
    if initial is not None:  # resumed: the learner acts as the last refit on the aggregate left it
        fit_supervised(model, initial, sup_cfg, rng, precision, split=split)
    while session.remaining > 0 and idle < max_idle_episodes:
        beta = dagger_beta(cfg, iteration)
        # the iteration's quota ends at a multiple of it, also when resumed part-way through one
        limit = min(session.spent + session.remaining, (iteration + 1) * max(1, cfg.quota))
        while session.spent < limit and idle < max_idle_episodes:
            spent_before = session.spent
            labeler = _EpisodeLabeler(env, session, spec.vocabulary, episode, limit, once=cfg.repeats == "once")
            steps = _dagger_episode(env, executor, action_index, labeler, model, rng, beta, next(seeds))
            episode += 1
            stats.episodes += 1
            stats.env_steps += steps
            idle = idle + 1 if session.spent == spent_before else 0
            if labeler.rows:
                aggregate.append(labeler.pairs())  # unlike BC, every episode is kept
        fit = None
        if aggregate:
            fit = fit_supervised(model, LabeledPairs.concat(aggregate), sup_cfg, rng, precision, split=split)
        record = {"iteration": iteration, "beta": beta, "labels_spent": session.spent,
                  "pairs": sum(len(p) for p in aggregate), "val_accuracy": fit.val_accuracy if fit else float("nan")}
        stats.per_iteration.append(record)
        if on_iteration is not None:
            on_iteration(record)
        iteration += 1
    stats.labels_bought = session.spent - spent_at_start
    stats.stopped_idle = session.remaining > 0
    pairs = LabeledPairs.concat(aggregate) if aggregate else None
    stats.pairs_kept = len(pairs) if pairs is not None else 0
    return pairs, stats


@inference_threads()
def _dagger_episode(env, executor, action_index, labeler: _EpisodeLabeler, model, rng, beta: float,
                    episode_seed: int) -> int:
    """One mixture episode; returns its env steps. Each tick, the expert acts with probability beta."""
    obs, _ = env.reset(seed=episode_seed)
    done, step = False, 0
    try:
        while not done:
            if rng.random() < beta:  # the expert's answers drive this tick
                result = executor.tick(lambda q, obs=obs, step=step: labeler.label(obs, q, step))
            else:  # the learner drives; the expert labels every query it visited
                result = executor.tick_probs(learner_probs(model, obs))  # the runtime's greedy rule
                for v in result.visits:
                    labeler.label(obs, v.query_id, step)
            obs, _, terminated, truncated, _ = env.step(action_index[result.action])
            done, step = terminated or truncated, step + 1
    except _QuotaReached:
        pass
    return step


