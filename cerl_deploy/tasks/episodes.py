"""Greedy episodes of a tree on a built-in env, with per-tick latency split into its parts.

Evaluation episodes are a fixed list: episode ``i`` is reset with seed ``EVAL_SEED_BASE + i``.
Training never draws seeds from ``[EVAL_SEED_BASE, EVAL_SEED_BASE + 10**6)``. :func:`run_episodes`
is the one episode loop: ``cerl-run`` and training's evaluation (``training.evaluate``) both play
through it, one env or a pool of envs, and grade with :class:`DecisionGrader`.

Two kinds of deciders play the episodes:

- a *stepper*, anything with ``step(obs) -> Decision`` (a :class:`~cerl_deploy.runtime.Runtime`,
  or training's :class:`~training.evaluate.TorchPolicy`), and ``step_batch`` for a pool of envs;
- an :class:`Answerer` (``begin_tick(obs) -> decide``), e.g. an expert behind
  :class:`~cerl_deploy.experts.answerer.ExpertAnswerer`, which
  :class:`AnswererStepper` wraps into a stepper with the same latency split.

Per tick the report keeps the latency segments ``total``, ``model`` (the model calls, or the
oracle's answers in expert mode), ``tree``, ``rest`` (see :class:`TickLatency`) and ``env_step``;
per condition node its calls (and latency when the decider profiles nodes); and, with
``check_oracle=True``, the agreement of every visited decision with ``env.answer(query)`` (the
decision accuracy at deployment), computed outside the timed tick.
"""

from __future__ import annotations

import hashlib
import time
from collections import defaultdict
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Iterable, Iterator, Protocol, Sequence

import numpy as np

from cerl_deploy.decision import LATENCY_SEGMENTS, Decision, TickLatency
from cerl_deploy.executor import Decide, Executor, Visit
from cerl_deploy.experts.answerer import ExpertAnswerer
from cerl_deploy.experts.oracle import OracleExpert
from cerl_deploy.profiling import LatencyLog, summarize
from cerl_deploy.tree import TreeSpec

if TYPE_CHECKING:  # the envs need the [tasks] extra; this harness only calls their methods
    from cerl_deploy.tasks.base import CerlEnv

EVAL_SEED_BASE = 1_000_000
SEGMENTS = LATENCY_SEGMENTS + ("env_step",)


def training_episode_seeds(seed: int) -> Iterator[int]:
    """The reset seeds of a training run's expert episodes, in order, never an evaluation seed.

    ``cerl-train --seed S``'s BC phase plays its ``i``-th expert episode on the ``i``-th seed of
    ``training_episode_seeds(S)``; recording frames from those seeds (``examples/record_frames.py
    --bc-seed S``) replays the same episodes without torch.
    """
    rng = np.random.default_rng([seed, 0xBC])
    while True:
        yield int(rng.integers(0, EVAL_SEED_BASE))


class Answerer(Protocol):
    """Answers the conditions of one tick. ``begin_tick`` may do the batched work (a model call)."""

    name: str

    def begin_tick(self, obs: np.ndarray) -> Decide: ...


class Stepper(Protocol):
    """Decides one tick from an observation (a :class:`~cerl_deploy.runtime.Runtime` is one).

    A stepper may also have ``step_batch(observations [N, H, W, 3]) -> list[Decision]`` (one model
    call for N envs): :func:`run_episodes` uses it when it plays a pool of envs.
    """

    def step(self, obs: np.ndarray) -> Decision: ...


class AnswererStepper:
    """An :class:`Answerer` and an executor as a stepper: ``model`` time = the answering time.

    A query is asked at most once per tick; a condition node that repeats it gets the same answer.
    ``Decision.probs`` holds 1.0 / 0.0 for the answered queries and NaN for the others.
    """

    def __init__(self, spec: TreeSpec, answerer: Answerer, executor: Executor | None = None,
                 profile_nodes: bool = True):
        self.tree = spec
        self.answerer = answerer
        self.profile_nodes = profile_nodes
        self._executor = executor or Executor(spec)
        self._nan_row = np.full(len(spec.vocabulary), np.nan, dtype=np.float32)

    def step(self, obs: np.ndarray) -> Decision:
        pc = time.perf_counter
        t0 = pc()
        decide = self.answerer.begin_tick(obs)
        t1 = pc()
        probs = self._nan_row.copy()
        times: list[float] = []
        add = times.append
        answering = 0.0
        # One answer per query per tick, as the checker assumes and a model's row of answers gives:
        # asked again, a noisy oracle would draw fresh noise and a VLM would be paid again.
        answers: dict[int, bool] = {}

        def timed_decide(query_id: int) -> bool:
            nonlocal answering
            s = pc()
            answer = answers.get(query_id)
            if answer is None:
                answer = answers[query_id] = bool(decide(query_id))
            e = pc()
            answering += e - s
            add(s)
            add(e)
            probs[query_id] = answer
            return answer

        result = self._executor.tick(timed_decide)
        t2 = pc()
        latency = TickLatency(t0, t2 - t0, (t1 - t0) + answering, (t2 - t1) - answering, 0.0, 1, 1)
        return Decision(result.action, result, latency, probs, tuple(times) if self.profile_nodes else None)


@dataclass
class TickRecord:
    """Everything about one tick that the hooks (rerun logger, trace writer) may want."""

    episode: int
    step: int
    tick: int
    obs: np.ndarray
    decision: Decision
    oracle: list[bool] | None
    env_start: float
    env_time: float
    reward: float


TickHook = Callable[[TickRecord], None]


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    episode_return: float
    length: int
    conditions: int
    decisions_checked: int = 0
    decisions_agreed: int = 0
    latency_ms: dict[str, dict[str, float]] = field(default_factory=dict)

    @property
    def decision_accuracy(self) -> float | None:
        return self.decisions_agreed / self.decisions_checked if self.decisions_checked else None

    def to_dict(self) -> dict[str, Any]:
        return {"seed": self.seed, "success": self.success, "episode_return": self.episode_return,
                "length": self.length, "conditions": self.conditions,
                "decision_accuracy": self.decision_accuracy, "latency_ms": self.latency_ms}


@dataclass
class RunReport:
    """Aggregates over the episodes, and the latency summaries (ms) per tick segment and node."""

    episodes: list[EpisodeResult] = field(default_factory=list)
    latency: LatencyLog = field(default_factory=LatencyLog)
    node_calls: dict[int, int] = field(default_factory=lambda: defaultdict(int))
    node_latency: dict[int, list[float]] = field(default_factory=lambda: defaultdict(list))
    node_checked: dict[int, int] = field(default_factory=lambda: defaultdict(int))
    node_agreed: dict[int, int] = field(default_factory=lambda: defaultdict(int))
    pair_agreed: dict[tuple[bytes, int], bool] = field(default_factory=dict)  # per distinct (image, query)
    spec: TreeSpec | None = None
    decide_s: float = 0.0
    """Wall seconds spent deciding (the deciders' calls: model and tree), summed over the ticks."""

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

    @property
    def decision_accuracy(self) -> float | None:
        """Agreement of the visited decisions with the oracle (None when not checked)."""
        checked = sum(e.decisions_checked for e in self.episodes)
        return sum(e.decisions_agreed for e in self.episodes) / checked if checked else None

    @property
    def distinct_decision_accuracy(self) -> float | None:
        """The same over distinct (image, query) pairs, each counted once: a policy stuck repeating
        one mistake until the time limit weighs on :attr:`decision_accuracy` once per repeat."""
        pairs = self.pair_agreed
        return sum(pairs.values()) / len(pairs) if pairs else None

    def episode_latency_summary(self) -> dict[str, dict[str, float]]:
        """Percentiles over the episodes of each episode's mean tick latency (ms)."""
        out = {}
        for segment in SEGMENTS:
            means = [e.latency_ms[segment]["mean"] / 1e3 for e in self.episodes
                     if e.latency_ms.get(segment, {}).get("n")]
            if means:
                out[segment] = summarize(means)
        return out

    def node_table(self) -> list[dict[str, Any]]:
        """Per condition node: calls, latency summary (ms) and decision accuracy."""
        rows = []
        for node_id in sorted(self.node_calls):
            node = self.spec.nodes[node_id] if self.spec is not None else None
            checked = self.node_checked.get(node_id, 0)
            rows.append({
                "node_id": node_id,
                "name": node.name if node else "",
                "query": node.function if node else "",
                "calls": self.node_calls[node_id],
                "latency_ms": summarize(self.node_latency[node_id]) if self.node_latency.get(node_id) else {"n": 0},
                "decision_accuracy": self.node_agreed.get(node_id, 0) / checked if checked else None,
            })
        return rows

    def to_dict(self) -> dict[str, Any]:
        return {
            "episodes": len(self.episodes),
            "success_rate": self.success_rate,
            "mean_return": self.mean_return,
            "mean_length": self.mean_length,
            "conditions_per_tick": self.conditions_per_tick,
            "decision_accuracy": self.decision_accuracy,
            "distinct_decision_accuracy": self.distinct_decision_accuracy,
            "latency_ms": self.latency.summary(),
            "episode_latency_ms": self.episode_latency_summary(),
            "nodes": self.node_table(),
            "per_episode": [e.to_dict() for e in self.episodes],
        }


def image_digest(image: np.ndarray) -> bytes:
    """A key for "the same image" when counting distinct (image, query) pairs of one run."""
    return hashlib.blake2b(np.ascontiguousarray(image).data, digest_size=16).digest()


class DecisionGrader:
    """Grades visited decisions against the env's oracle: the decision accuracy over all of them,
    per condition node, and over the distinct (image, query) pairs (each counted once).

    ``cerl-run``'s report and training's evaluation both grade with this class. The dicts may be
    given, to fill a report's own.
    """

    def __init__(self, vocabulary: Sequence[str], node_checked: dict[int, int] | None = None,
                 node_agreed: dict[int, int] | None = None, pairs: dict[tuple[bytes, int], bool] | None = None):
        self.vocabulary = vocabulary
        self.node_checked = defaultdict(int) if node_checked is None else node_checked
        self.node_agreed = defaultdict(int) if node_agreed is None else node_agreed
        self.pairs = {} if pairs is None else pairs
        self.checked = self.agreed = 0

    def grade(self, env: CerlEnv, obs: np.ndarray, visits: Sequence[Visit]) -> list[bool]:
        """Grade one tick's visits (the decisions made on ``obs``); returns the oracle's answers."""
        truths = [env.answer(self.vocabulary[v.query_id]) for v in visits]
        image_key = image_digest(obs)
        for v, truth in zip(visits, truths):
            agrees = v.decision == truth
            self.node_checked[v.node_id] += 1
            self.pairs[image_key, v.query_id] = agrees
            if agrees:
                self.node_agreed[v.node_id] += 1
                self.agreed += 1
        self.checked += len(visits)
        return truths

    @property
    def accuracy(self) -> float:
        return self.agreed / self.checked if self.checked else float("nan")

    @property
    def distinct_accuracy(self) -> float:
        return sum(self.pairs.values()) / len(self.pairs) if self.pairs else float("nan")


def run_episodes(env: CerlEnv | Sequence[CerlEnv], spec: TreeSpec, decider: Answerer | Stepper, episodes: int,
                 seed_base: int = EVAL_SEED_BASE, executor: Executor | None = None, *,
                 check_oracle: bool = False, hooks: Iterable[TickHook] = (),
                 into: RunReport | None = None) -> RunReport:
    """Play ``episodes`` greedy episodes; the tree's actions go to the env by label.

    ``decider`` is a stepper (``step(obs) -> Decision``) or an :class:`Answerer`. With
    ``check_oracle`` every visited decision is compared with ``env.answer(query)`` after the tick.
    ``hooks`` are called with a :class:`TickRecord` after every env step. ``into`` is a report to
    fill instead of a new one: when the decider fails part-way (an expert that stops answering),
    the caller still holds the finished episodes (its per-tick figures, latency and the node table,
    also count the ticks of the episode cut short).

    ``env`` may be a list of envs, a pool that plays the episodes together: one
    ``decider.step_batch(observations)`` call (one model call) per step of the pool, each env
    taking the next episode of the list when its own ends. An episode's seed, and so its play, does
    not depend on the pool's size; ``report.episodes`` is in episode order. With a pool, each tick
    records the latency of its batch (``TickLatency.batch``).
    """
    stepper: Stepper = decider if hasattr(decider, "step") else AnswererStepper(spec, decider, executor)  # type: ignore[arg-type]
    envs = list(env) if isinstance(env, (list, tuple)) else [env]
    envs = envs[:max(1, min(len(envs), episodes))]
    decide_all = _batch_decider(stepper) if len(envs) > 1 else (lambda observations: [stepper.step(observations[0])])
    action_index = {label: envs[0].action_index(label) for label in spec.actions}
    hooks = tuple(hooks)
    report = into if into is not None else RunReport(spec=spec)
    calls, node_latency = report.node_calls, report.node_latency
    grader = DecisionGrader(spec.vocabulary, report.node_checked, report.node_agreed, report.pair_agreed)
    pc = time.perf_counter
    tick_index = 0
    first_result = len(report.episodes)
    playing: list[_Episode | None] = [None] * len(envs)
    next_episode = 0

    def start(slot: int) -> None:
        nonlocal next_episode
        obs, _ = envs[slot].reset(seed=seed_base + next_episode)
        playing[slot] = _Episode(next_episode, obs)
        next_episode += 1

    for slot in range(len(envs)):
        if next_episode < episodes:
            start(slot)
    while True:
        active = [slot for slot, episode in enumerate(playing) if episode is not None]
        if not active:
            break
        d0 = pc()
        decisions = decide_all([playing[slot].obs for slot in active])  # type: ignore[union-attr]
        report.decide_s += pc() - d0
        for slot, decision in zip(active, decisions):
            ep, slot_env = playing[slot], envs[slot]
            assert ep is not None
            obs = ep.obs
            visits = decision.trace.visits
            oracle = grader.grade(slot_env, obs, visits) if check_oracle else None
            if oracle is not None:
                ep.checked += len(visits)
                ep.agreed += sum(v.decision == truth for v, truth in zip(visits, oracle))
            times = decision.node_times
            for k, v in enumerate(visits):
                calls[v.node_id] += 1
                if times is not None:
                    node_latency[v.node_id].append(times[2 * k + 1] - times[2 * k])
            e0 = pc()
            next_obs, reward, terminated, truncated, info = slot_env.step(action_index[decision.action])
            env_time = pc() - e0
            lat = decision.latency
            segments = dict(total=lat.total, model=lat.model, tree=lat.tree, rest=lat.rest, env_step=env_time)
            report.latency.add(**segments)
            ep.log.add(**segments)
            for hook in hooks:
                hook(TickRecord(ep.index, ep.length, tick_index, obs, decision, oracle, e0, env_time, float(reward)))
            ep.obs = next_obs
            ep.total += reward
            ep.length += 1
            ep.conditions += len(visits)
            tick_index += 1
            if terminated or truncated:
                report.episodes.append(EpisodeResult(seed_base + ep.index, bool(info.get("success")), ep.total,
                                                     ep.length, ep.conditions, ep.checked, ep.agreed,
                                                     ep.log.summary()))
                playing[slot] = None
                if next_episode < episodes:
                    start(slot)
    report.episodes[first_result:] = sorted(report.episodes[first_result:], key=lambda e: e.seed)
    return report


@dataclass
class _Episode:
    """One env's episode in progress (see :func:`run_episodes`)."""

    index: int
    obs: np.ndarray
    total: float = 0.0
    length: int = 0
    conditions: int = 0
    checked: int = 0
    agreed: int = 0
    log: LatencyLog = field(default_factory=LatencyLog)


def _batch_decider(stepper: Stepper) -> Callable[[list[np.ndarray]], Sequence[Decision]]:
    """One call for a pool's observations: ``step_batch`` where the stepper has one (a Runtime,
    training's policy), else one ``step`` per observation (an expert)."""
    step_batch = getattr(stepper, "step_batch", None)
    if step_batch is not None:
        return lambda observations: step_batch(np.stack(observations))
    return lambda observations: [stepper.step(obs) for obs in observations]


def oracle_observations(spec: TreeSpec, env_name: str, count: int, image_size: int,
                        seed: int = 0) -> tuple[np.ndarray, str] | None:
    """``count`` frames of the tree's rollouts on a built-in env, answered by its oracle (episode
    ``i`` reset with ``seed + i``); None when the oracle cannot answer every query of the tree."""
    from cerl_deploy.tasks import make_env

    env = make_env(env_name, image_size=image_size)
    try:
        if not all(q in env.ORACLE for q in spec.vocabulary):
            return None
        stepper = AnswererStepper(spec, ExpertAnswerer(OracleExpert(), env, spec), profile_nodes=False)
        index = {a: env.action_index(a) for a in spec.actions}
        frames = []
        episode = 0
        while len(frames) < count:
            obs, _ = env.reset(seed=seed + episode)
            episode += 1
            done = False
            while not done and len(frames) < count:
                frames.append(obs)
                obs, _, terminated, truncated, _ = env.step(index[stepper.step(obs).action])
                done = terminated or truncated
        return np.stack(frames), f"{len(frames)} frames of {env_name} oracle rollouts ({episode} episodes)"
    finally:
        env.close()
