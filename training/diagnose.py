"""Where a run's condition model disagrees with the oracle, and why (``cerl-diagnose RUN_DIR``).

The held-out set: the fixed evaluation episodes (seeds ``EVAL_SEED_BASE + i``, never trained on)
played twice, once driven by the expert (the oracle answers every condition, the traversal
follows them) and once by the learner (the run's model, greedy). On every state of both, the
oracle labels *every* query of the vocabulary and the model answers every query, so each query
is graded on every state ("all queries"), and separately on the states where the traversal
visited it ("visited": the decisions that choose the action, the paper's decision accuracy).

Per query and split (expert-visited / learner-visited states): accuracy with its 95% Wilson
interval, and the confusion counts (TP, FP, FN, TN; "positive" is the answer True).

Repetition: a greedy policy in a deterministic env that errs where it turns in place or faces a
wall sees the same image again and repeats the same wrong decision until the step limit. A
learner decision is a *repeat* when its (image, query) pair already occurred earlier in the
same episode; the wrong visited decisions split into first visits and repeats, which tells how
much of the decision-accuracy gap is looping rather than misreading new states.

Label distribution: the labels the run's budget bought (``labels.sqlite``), counted per query and
answer, next to the share of True on the expert-visited states; an answer bought fewer than
``RARE_LABELS`` times (or under ``RARE_SHARE`` of that query's labels) is flagged rare, none at
all absent.

Outputs in the run folder: ``diagnosis.md`` and ``diagnosis.png`` (per-query accuracy bars with
value labels and Wilson intervals); ``--json PATH`` also writes the figures as JSON.
"""

from __future__ import annotations

import sqlite3
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Protocol

import numpy as np
import torch

from cerl_deploy.errors import CerlError
from cerl_deploy.stats import wilson_interval
from cerl_deploy.tasks import make_env
from cerl_deploy.tasks.env_spec import EnvSpec, register
from cerl_deploy.tasks.episodes import EVAL_SEED_BASE, image_digest
from cerl_deploy.executor import Executor
from cerl_deploy.tree import TreeSpec
from training.checkpoint import Checkpoint
from training.config import RL_METHODS
from training.imitation import DaggerConfig
from training.model import ConditionClassifier
from training.ppo import PPOConfig
from training.precision import inference_threads
from training.run_files import read_json

SPLITS = ("expert", "learner")
RARE_LABELS = 20
"""An answer bought fewer times than this for its query is flagged rare."""
RARE_SHARE = 0.05
"""... or one that is under this share of its query's labels."""


class Predictor(Protocol):
    """Answers every query of the vocabulary on the env's current state: ``bool [V]``."""

    def __call__(self, env, obs: np.ndarray) -> np.ndarray: ...


class ModelPredictor:
    """The run's classifier, greedy (p(True) >= 0.5), in fp32 as exported."""

    def __init__(self, model: ConditionClassifier):
        self.model = model.eval()

    @torch.no_grad()
    def __call__(self, env, obs: np.ndarray) -> np.ndarray:
        logits = self.model(torch.from_numpy(np.ascontiguousarray(obs)[None]))[0]
        return (logits[:, 1] >= logits[:, 0]).numpy()


class OraclePredictor:
    """The env's oracle as a predictor: the reference that every diagnosis must grade 100%."""

    def __init__(self, vocabulary: tuple[str, ...]):
        self.vocabulary = vocabulary

    def __call__(self, env, obs: np.ndarray) -> np.ndarray:
        return np.array([env.answer(q) for q in self.vocabulary], dtype=bool)


@dataclass
class StateRecords:
    """One split's states: per tick the oracle's and the model's answer to every query."""

    truths: np.ndarray  # bool [T, V]
    predictions: np.ndarray  # bool [T, V]
    visited: np.ndarray  # bool [T, V]: the traversal of the driving policy asked it
    repeated: np.ndarray  # bool [T, V]: the same (image, query) occurred earlier in the episode
    episode: np.ndarray  # int [T]
    successes: list[bool]


def roll_out(env, spec: TreeSpec, predict: Predictor, driver: str, episodes: int,
             seed_base: int = EVAL_SEED_BASE) -> StateRecords:
    """Play ``episodes`` evaluation episodes driven by the ``expert`` (oracle answers) or the
    ``learner`` (``predict``'s answers) and record every query's label and prediction per state."""
    vocabulary = spec.vocabulary
    executor = Executor(spec)
    action_index = {label: env.unwrapped.action_index(label) for label in spec.actions}
    truths, predictions, visited, repeated, episode_of, successes = [], [], [], [], [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed_base + episode)
        seen: set[bytes] = set()
        done, info = False, {}
        while not done:
            truth = np.array([env.answer(q) for q in vocabulary], dtype=bool)
            prediction = np.asarray(predict(env, obs), dtype=bool)
            result = executor.tick_row(truth if driver == "expert" else prediction)
            mask = np.zeros(len(vocabulary), dtype=bool)
            for v in result.visits:
                mask[v.query_id] = True
            key = image_digest(obs)
            truths.append(truth)
            predictions.append(prediction)
            visited.append(mask)
            repeated.append(np.full(len(vocabulary), key in seen))  # a repeated image repeats every pair
            episode_of.append(episode)
            seen.add(key)
            obs, _, terminated, truncated, info = env.step(action_index[result.action])
            done = terminated or truncated
        successes.append(bool(info.get("success", False)))
    shape = (0, len(vocabulary))
    stack = lambda rows: np.stack(rows) if rows else np.zeros(shape, dtype=bool)  # noqa: E731
    return StateRecords(stack(truths), stack(predictions), stack(visited), stack(repeated),
                        np.array(episode_of, dtype=np.int64), successes)


@dataclass
class Confusion:
    """Counts of one query's answers against the oracle's (positive = True)."""

    tp: int = 0
    fp: int = 0
    fn: int = 0
    tn: int = 0

    @classmethod
    def of(cls, truth: np.ndarray, prediction: np.ndarray) -> "Confusion":
        return cls(int(np.sum(truth & prediction)), int(np.sum(~truth & prediction)),
                   int(np.sum(truth & ~prediction)), int(np.sum(~truth & ~prediction)))

    @property
    def n(self) -> int:
        return self.tp + self.fp + self.fn + self.tn

    @property
    def correct(self) -> int:
        return self.tp + self.tn

    @property
    def accuracy(self) -> float | None:
        return self.correct / self.n if self.n else None

    @property
    def interval(self) -> tuple[float, float] | None:
        return wilson_interval(self.correct, self.n) if self.n else None

    def to_dict(self) -> dict:
        return {**asdict(self), "n": self.n, "accuracy": self.accuracy,
                "ci95": list(self.interval) if self.n else None}


@dataclass
class Repetition:
    """The learner's wrong visited decisions split into first visits and repeats."""

    decisions: int
    wrong: int
    wrong_first_visits: int
    wrong_repeats: int
    first_visit_decisions: int
    episodes_with_repeats: int
    failed_episodes_with_repeats: int

    @property
    def accuracy(self) -> float | None:
        return 1 - self.wrong / self.decisions if self.decisions else None

    @property
    def first_visit_accuracy(self) -> float | None:
        n = self.first_visit_decisions
        return 1 - self.wrong_first_visits / n if n else None

    @property
    def repeat_share_of_errors(self) -> float | None:
        return self.wrong_repeats / self.wrong if self.wrong else None

    def to_dict(self) -> dict:
        return {**asdict(self), "accuracy": self.accuracy, "first_visit_accuracy": self.first_visit_accuracy,
                "repeat_share_of_errors": self.repeat_share_of_errors}


def repetition(records: StateRecords) -> Repetition:
    """How much of ``records``' wrong visited decisions are repeats of an (image, query) pair."""
    wrong = records.visited & (records.truths != records.predictions)
    first = records.visited & ~records.repeated
    with_repeats = {int(e) for e in records.episode[records.repeated.any(axis=1)]} if len(records.episode) else set()
    return Repetition(decisions=int(records.visited.sum()), wrong=int(wrong.sum()),
                      wrong_first_visits=int((wrong & ~records.repeated).sum()),
                      wrong_repeats=int((wrong & records.repeated).sum()), first_visit_decisions=int(first.sum()),
                      episodes_with_repeats=len(with_repeats),
                      failed_episodes_with_repeats=sum(not records.successes[e] for e in with_repeats))


@dataclass
class LabelCount:
    """How many labels of each answer the budget bought for one query."""

    query: str
    true: int
    false: int
    expert_true_share: float | None  # share of True on the expert-visited states (held-out)

    @property
    def flags(self) -> list[str]:
        total = self.true + self.false
        if total == 0:
            return ["never labelled"]
        out = []
        for name, count in (("True", self.true), ("False", self.false)):
            if count == 0:
                out.append(f"no {name}")
            elif count < RARE_LABELS or count < RARE_SHARE * total:
                out.append(f"rare {name}")
        return out

    def to_dict(self) -> dict:
        return {**asdict(self), "flags": self.flags}


def label_distribution(store_path: Path, vocabulary: tuple[str, ...],
                       expert: StateRecords | None = None) -> list[LabelCount] | None:
    """Per query, the labels of each answer in the run's label store (``None`` without a store)."""
    if not store_path.exists():
        return None
    try:  # read-only: a diagnosis never writes to the labels a run paid for
        db = sqlite3.connect(f"file:{store_path}?mode=ro", uri=True)
        try:
            rows = db.execute("SELECT query, label, COUNT(*) FROM labels GROUP BY query, label").fetchall()
        finally:
            db.close()
    except sqlite3.DatabaseError as exc:
        raise CerlError(f"{store_path}: not a readable label store ({exc})") from None
    counts = Counter({(q, bool(label)): n for q, label, n in rows})
    out = []
    for i, query in enumerate(vocabulary):
        share = None
        if expert is not None and expert.visited[:, i].any():
            share = float(expert.truths[expert.visited[:, i], i].mean())
        out.append(LabelCount(query, counts[query, True], counts[query, False], share))
    return out


@dataclass
class Diagnosis:
    """Everything the report shows; :meth:`to_dict` is the ``--json`` content."""

    run_dir: str
    task: str
    method: str
    budget: int | None
    episodes: int
    vocabulary: tuple[str, ...]
    names: tuple[str, ...]  # a short name per query: its first condition node's name
    success_rate: dict[str, float]
    all_queries: dict[str, list[Confusion]]  # split -> per query, on every state
    visited: dict[str, list[Confusion]]  # split -> per query, where the traversal asked it
    repetition: Repetition
    labels: list[LabelCount] | None
    label_total: int = 0
    settings: dict = field(default_factory=dict)  # the run's training settings that shape the labels and the fit

    def decision_accuracy(self, split: str) -> float | None:
        total = sum(c.n for c in self.visited[split])
        return sum(c.correct for c in self.visited[split]) / total if total else None

    def to_dict(self) -> dict:
        per_query = []
        for i, query in enumerate(self.vocabulary):
            per_query.append({
                "query": query, "name": self.names[i],
                **{f"{split}_all": self.all_queries[split][i].to_dict() for split in SPLITS},
                **{f"{split}_visited": self.visited[split][i].to_dict() for split in SPLITS},
                **({"labels": self.labels[i].to_dict()} if self.labels is not None else {}),
            })
        return {"run_dir": self.run_dir, "task": self.task, "method": self.method, "budget": self.budget,
                "episodes": self.episodes, "success_rate": self.success_rate,
                "decision_accuracy": {s: self.decision_accuracy(s) for s in SPLITS},
                "repetition": self.repetition.to_dict(), "label_total": self.label_total,
                "settings": self.settings, "queries": per_query}


def query_names(spec: TreeSpec) -> tuple[str, ...]:
    """Each query's first condition node's name (the tree's short handle for a long question)."""
    names: dict[int, str] = {}
    for node in spec.conditions:
        names.setdefault(node.query_id, node.name or f"query {node.query_id}")
    return tuple(names.get(i, f"query {i}") for i in range(len(spec.vocabulary)))


def diagnose_with(env, spec: TreeSpec, predict: Predictor, episodes: int, *, run_dir: str = "", task: str = "",
                  method: str = "", budget: int | None = None, store_path: Path | None = None,
                  seed_base: int = EVAL_SEED_BASE) -> Diagnosis:
    """The diagnosis of ``predict`` on ``env``'s evaluation episodes (any predictor: tests pass the oracle)."""
    missing = [q for q in spec.vocabulary if q not in env.ORACLE]
    if missing:
        raise CerlError(f"{task or 'the env'}: its oracle cannot answer {len(missing)} of the tree's queries "
                        f"(first: {missing[0][:80]!r}); a diagnosis needs an oracle label for every query")
    records = {split: roll_out(env, spec, predict, split, episodes, seed_base) for split in SPLITS}
    vocab = range(len(spec.vocabulary))
    all_queries = {s: [Confusion.of(r.truths[:, i], r.predictions[:, i]) for i in vocab] for s, r in records.items()}
    visited = {s: [Confusion.of(r.truths[r.visited[:, i], i], r.predictions[r.visited[:, i], i]) for i in vocab]
               for s, r in records.items()}
    labels = label_distribution(store_path, spec.vocabulary, records["expert"]) if store_path else None
    label_total = sum(c.true + c.false for c in labels) if labels else 0
    return Diagnosis(run_dir, task, method, budget, episodes, spec.vocabulary, query_names(spec),
                     {s: float(np.mean(r.successes)) if r.successes else float("nan") for s, r in records.items()},
                     all_queries, visited, repetition(records["learner"]), labels, label_total)


def load_run(run_dir: str | Path, task: str | None = None) -> tuple[dict, Checkpoint]:
    """A run folder's ``config.json`` and ``model.pt`` (weights-only loading), with its own env
    registered; ``task`` is the env for a run on recorded frames (``config["task"]`` is set to it)."""
    run = Path(run_dir)
    if not run.is_dir():
        raise CerlError(f"{run}: no such run folder")
    config_path, model_path = run / "config.json", run / "model.pt"
    for path in (config_path, model_path):
        if not path.exists():
            raise CerlError(f"{path}: missing; is {run} a finished cerl-train run folder?")
    config = read_json(config_path)
    if not isinstance(config, dict) or not isinstance(config.get("task"), str):
        raise CerlError(f"{config_path}: $.task: expected the task name (a string)")
    if not config["task"]:
        if task is None:
            raise CerlError(f"{config_path}: $.task: a run on recorded frames (--frames) has no env; "
                            "name the one to diagnose it in with --env")
        config["task"] = task
    elif task is not None and task != config["task"]:
        raise CerlError(f"{run}: trained on {config['task']!r}; --env is for runs on recorded frames")
    if isinstance(config.get("env"), dict):  # an own env: make it with the options it was trained with
        try:
            register(EnvSpec(**config["env"]))
        except TypeError as exc:
            raise CerlError(f"{config_path}: $.env: {exc}") from None
    return config, Checkpoint.load(model_path)


@inference_threads()
def diagnose(run_dir: str | Path, episodes: int | None = None, make: Callable = make_env,
             task: str | None = None) -> Diagnosis:
    """The diagnosis of a run folder on its evaluation episodes (default: as many as it evaluated);
    ``task``: the env of a run on recorded frames."""
    config, checkpoint = load_run(run_dir, task)
    episodes = int(episodes or config.get("eval_episodes") or 100)
    env = make(config["task"], image_size=checkpoint.model.config.image_size)
    diagnosis = diagnose_with(env, checkpoint.tree, ModelPredictor(checkpoint.model), episodes, run_dir=str(run_dir),
                         task=config["task"], method=str(config.get("requested_method", checkpoint.method)),
                         budget=config.get("budget"), store_path=Path(run_dir) / "labels.sqlite")
    diagnosis.settings = run_settings(config, checkpoint.model.config.image_size)
    return diagnosis


def run_settings(config: dict, image_size: int) -> dict:
    """What of ``config.json`` shapes the labels and the fit (absent keys: the defaults of older runs)."""
    supervised = config.get("supervised") if isinstance(config.get("supervised"), dict) else {}
    ppo = config.get("ppo") if isinstance(config.get("ppo"), dict) else {}
    settings = {"seed": config.get("seed"), "image_size": image_size, "image_encoder": config.get("image_encoder", "table3"),
                "bc_labels": config.get("bc_labels", "visited"), "bc_explore": config.get("bc_explore", 0.0),
                "sup_epochs": supervised.get("epochs"), "sup_class_weight": supervised.get("class_weight", "none"),
                "sup_augment": supervised.get("augment", "none"),
                "sup_patience_from": supervised.get("patience_from", "start"), "er_coef": config.get("er_coef"),
                "init": config.get("init"), **_dagger_settings(config)}
    if config.get("method") in RL_METHODS:  # the profile's count or --iterations: the RL phase's length
        settings["iterations"] = config.get("iterations")
    # Options off by default are named only where a run turned them on.
    if config.get("bc_unvisited"):
        settings["bc_unvisited"] = config["bc_unvisited"]
    if config.get("loop_labels"):
        settings.update(loop_labels=config["loop_labels"], loop_episodes=config.get("loop_episodes"),
                        loop_share=config.get("loop_share"))
    if config.get("revisit_penalty"):
        settings["revisit_penalty"] = config["revisit_penalty"]
    if ppo.get("entropy_coef", PPOConfig.entropy_coef) != PPOConfig.entropy_coef:
        settings["entropy_coef"] = ppo["entropy_coef"]
    return settings


def _dagger_settings(config: dict) -> dict:
    """DAgger's mixture schedule, for runs that ran DAgger."""
    dagger = config.get("dagger") if isinstance(config.get("dagger"), dict) else {}
    if "dagger" not in (config.get("method"), config.get("init")) or not dagger:
        return {}
    return {"dagger_beta0": dagger.get("beta0", DaggerConfig.beta0), "dagger_alpha": dagger.get("alpha", DaggerConfig.alpha),
            "dagger_quota": dagger.get("quota", DaggerConfig.quota), "dagger_repeats": dagger.get("repeats", DaggerConfig.repeats)}
