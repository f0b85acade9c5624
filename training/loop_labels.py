"""Labels on the learner's loops: the part of the budget that the RL phase spends where its greedy
policy repeats a state (``--loop-labels N``).

Why: at a few thousand labels the expert's own traversal never meets the states where a learner
gets stuck, so their answers are missing from D_sup ("Immediate Step Clear" False on BabyAI PickUp,
"DOWN is on valid path" False on FrozenLake 8x8's bottom row; docs/results.md, issue 21), and the
greedy policy, deterministic on its image, repeats the wrong answer there until the step limit.
DAgger's learner states come from the imitation policy, whose loops are not the ones the RL phase
ends with, and spend the budget on states that do not loop.

What: ``N`` labels of the budget are held back from the imitation phase. At each evaluation of the
RL phase but the last (a *round*), the current greedy policy plays ``episodes`` training episodes
(seeds from :func:`round_seeds`, never an evaluation seed). When an episode's image repeats, the
policy would replay the cycle from that image's first appearance to the step limit, so the episode
ends there, and the expert labels the queries the tree visited on each state of the cycle (the
oracle's verdict is taken when the state is visited, :meth:`LabelRequest.from_env`). The new pairs
join D_sup for expert regularization, so the classifier is taught the answers of the states it
loops on. Round ``r`` of ``R`` may fill the budget up to ``budget - N + ceil(N * r / R)``: the
loops of the last policies get their share, and what a round leaves unspent carries over.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from cerl_deploy.errors import CerlError
from cerl_deploy.executor import Executor
from cerl_deploy.experts.base import LabelRequest
from cerl_deploy.tasks import make_env
from cerl_deploy.tasks.episodes import EVAL_SEED_BASE
from cerl_deploy.tree import TreeSpec
from training.experts import LabelingSession
from training.imitation import learner_probs
from training.label_store import LabelStore
from training.model import ConditionClassifier
from training.precision import inference_threads
from training.supervised import LabeledPairs

LOOP_STREAM = 0x100B
"""Second seed word of a round's episode seeds, beside the run's seed and the round's iteration."""


def round_iterations(iterations: int, eval_interval: int) -> list[int]:
    """The PPO iterations (1-based) after which a round runs: every evaluation but the last."""
    return [i for i in range(eval_interval, iterations, eval_interval)]


def round_limit(budget: int, loop_labels: int, round_index: int, rounds: int) -> int:
    """How far round ``round_index`` (1-based) of ``rounds`` may fill the budget (module docstring)."""
    return budget - loop_labels + math.ceil(loop_labels * round_index / rounds)


def round_seeds(seed: int, iteration: int, episodes: int) -> list[int]:
    """Reset seeds of the round after PPO iteration ``iteration``: training seeds, never evaluation ones."""
    rng = np.random.default_rng([seed, LOOP_STREAM, iteration])
    return [int(s) for s in rng.integers(0, EVAL_SEED_BASE, size=episodes)]


@dataclass
class LoopRound:
    """What one round did."""

    episodes: int = 0
    looping: int = 0
    """Episodes whose image repeated before the episode ended."""
    labels_bought: int = 0
    rows: list[tuple[np.ndarray, int, bool]] = field(default_factory=list)
    """The new (image, query id, label) rows: pairs no earlier round kept."""

    def metrics(self) -> dict[str, int]:
        return {"loop/episodes": self.episodes, "loop/looping_episodes": self.looping,
                "loop/labels_bought": self.labels_bought, "loop/new_pairs": len(self.rows)}


def _cycle(env, executor: Executor, action_index: dict[str, int], model, vocabulary: tuple[str, ...],
           seed: int, episode: int) -> list[LabelRequest] | None:
    """Play one greedy episode; the label requests of its first cycle, or None when no image repeats."""
    obs, _ = env.reset(seed=seed)
    first_step: dict[bytes, int] = {}  # image -> the step it was first seen
    visited: list[list[LabelRequest]] = []  # per step, the requests of the queries the tree visited
    done = False
    while not done:
        key = obs.tobytes()
        if key in first_step:
            return [r for step in visited[first_step[key]:] for r in step]
        first_step[key] = len(visited)
        result = executor.tick_probs(learner_probs(model, obs))
        visited.append([LabelRequest.from_env(env, obs, vocabulary[v.query_id], episode=episode, step=len(visited))
                        for v in result.visits])
        obs, _, terminated, truncated, _ = env.step(action_index[result.action])
        done = terminated or truncated
    return None


@inference_threads()
def label_loops(model: ConditionClassifier, task: str, spec: TreeSpec, session: LabelingSession, image_size: int,
                seeds: list[int], limit: int, kept: set[tuple[str, int]]) -> LoopRound:
    """One round: greedy episodes on ``seeds``; the expert labels the states of each first cycle while
    the store holds fewer than ``limit`` labels. ``kept`` holds the (image key, query id) pairs earlier
    rounds kept; the new ones are added to it and returned as rows."""
    model.eval()
    env = make_env(task, image_size=image_size)
    executor = Executor(spec)
    action_index = {label: env.action_index(label) for label in spec.actions}
    capped = LabelingSession(session.expert, session.store, min(limit, session.budget))  # spent counts the whole store
    done, spent_before = LoopRound(), session.spent
    try:
        for episode, seed in enumerate(seeds):
            requests = _cycle(env, executor, action_index, model, spec.vocabulary, seed, episode)
            done.episodes += 1
            if requests is None:
                continue
            done.looping += 1
            for request, label in zip(requests, capped.try_label(requests)):
                pair = (LabelStore.image_key(request.image), spec.query_id(request.query))
                if label is None or pair in kept:  # not affordable this round, or already in ER's pairs
                    continue
                kept.add(pair)
                done.rows.append((request.image, pair[1], label))
    finally:
        env.close()
    done.labels_bought = session.spent - spent_before
    return done


class LoopLabels:
    """The rounds of one run and the pairs they kept, saved to ``path`` (``loop_pairs.npz``) after each
    round, so that ``--resume`` from the RL state of iteration ``start`` keeps the pairs of the rounds
    up to it (a round after it is played again and finds its labels in the store)."""

    def __init__(self, path, budget: int, loop_labels: int, iterations: int, eval_interval: int, episodes: int,
                 seed: int, start: int = 0, vocab_size: int | None = None):
        self.path, self.budget, self.loop_labels, self.episodes, self.seed = path, budget, loop_labels, episodes, seed
        self.vocab_size = vocab_size
        self.rounds = round_iterations(iterations, eval_interval)
        self.images, self.query_ids, self.labels, self.iterations = [], [], [], []
        if start and path.exists():
            self._load(start)
        self.kept = {(LabelStore.image_key(img), int(q)) for img, q in zip(self.images, self.query_ids)}

    def _load(self, start: int) -> None:
        try:
            with np.load(self.path, allow_pickle=False) as data:
                keep = data["iteration"] <= start
                images, query_ids, labels = data["images"][keep], data["query_ids"][keep], data["labels"][keep]
                iterations = data["iteration"][keep]
            if images.dtype != np.uint8 or images.ndim != 4 or not len(images) == len(query_ids) == len(labels):
                raise ValueError(f"arrays of {images.dtype}{list(images.shape)}, {len(query_ids)} and {len(labels)}")
            if len(query_ids) and self.vocab_size is not None and not 0 <= query_ids.min() <= query_ids.max() < self.vocab_size:
                raise ValueError(f"query ids outside the tree's {self.vocab_size} queries")
        except Exception as exc:  # zip, pickle refusal, missing arrays, bad shapes: any damage is one line
            reason = (str(exc).splitlines() or [type(exc).__name__])[0][:200]
            raise CerlError(f"{self.path}: not a readable loop-labels file ({reason}); delete it and state.pt "
                            "to restart the RL phase (the labels are kept in labels.sqlite)") from None
        self.images, self.query_ids = list(images), [int(q) for q in query_ids]
        self.labels, self.iterations = [bool(v) for v in labels], [int(i) for i in iterations]

    def due(self, iteration: int) -> bool:
        return iteration in self.rounds

    def run(self, model, task: str, spec: TreeSpec, session: LabelingSession, image_size: int,
            iteration: int) -> LoopRound:
        """The round after PPO iteration ``iteration``; its rows join :meth:`pairs` and the file."""
        limit = round_limit(self.budget, self.loop_labels, self.rounds.index(iteration) + 1, len(self.rounds))
        done = label_loops(model, task, spec, session, image_size, round_seeds(self.seed, iteration, self.episodes),
                           limit, self.kept)
        for image, query_id, label in done.rows:
            self.images.append(image)
            self.query_ids.append(query_id)
            self.labels.append(label)
            self.iterations.append(iteration)
        self._save()
        return done

    def __len__(self) -> int:
        return len(self.labels)

    def pairs(self) -> LabeledPairs | None:
        if not self.labels:
            return None
        return LabeledPairs(np.stack(self.images), np.array(self.query_ids, np.int64), np.array(self.labels, bool))

    def _save(self) -> None:
        if not self.labels:
            return
        pairs, tmp = self.pairs(), self.path.with_suffix(".tmp.npz")
        np.savez(tmp, images=pairs.images, query_ids=pairs.query_ids, labels=pairs.labels,
                 iteration=np.array(self.iterations, np.int64))
        tmp.replace(self.path)
