"""Real observations for parity checks and int8 calibration, with the expert's labels.

Two sources, in order of preference:

1. the run's label store (``labels.sqlite`` next to the checkpoint): the very images the expert
   labelled, with those labels (sparse: only the (image, query) pairs that were bought);
2. fresh rollouts of the checkpoint's task at its image size, labelled by the env's oracle for
   every vocabulary query. The policy is the checkpoint's tree answered by the oracle, with a
   share of random actions so that off-expert states appear too. Episode ``i`` of a block is
   reset with seed ``seed_base + i``; every seed stays below 1_000_000, the first evaluation
   seed (:data:`cerl_deploy.tasks.episodes.EVAL_SEED_BASE`), so exported-model checks never peek at
   evaluation episodes.
"""

from __future__ import annotations

import hashlib
import sqlite3
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from cerl_deploy.tasks import make_env
from cerl_deploy.errors import CerlError, TickError, UnknownQueryError
from cerl_deploy.executor import Executor
from cerl_deploy.tree import TreeSpec

PARITY_SEED_BASE = 900_000
CALIBRATION_SEED_BASE = 800_000
SEED_LIMIT = 1_000_000
LABEL_STORE_NAME = "labels.sqlite"
MIN_STORE_IMAGES = 16
"""A label store with fewer distinct images than this is too small to check a model on."""
RANDOM_ACTION_SHARE = 0.3
MAX_EPISODE_STEPS = 50


@dataclass
class Observations:
    """Images ``uint8 [N, H, W, 3]`` and expert labels ``bool [N, V]`` (valid where ``mask``)."""

    images: np.ndarray
    labels: np.ndarray
    mask: np.ndarray
    source: str

    def __len__(self) -> int:
        return len(self.images)

    @property
    def label_count(self) -> int:
        return int(self.mask.sum())

    def take(self, index: np.ndarray | slice, source: str | None = None) -> "Observations":
        return Observations(self.images[index], self.labels[index], self.mask[index], source or self.source)


def rollout_observations(task: str, image_size: int, vocabulary: Sequence[str], count: int, *,
                         seed_base: int = PARITY_SEED_BASE, tree: TreeSpec | None = None,
                         random_share: float = RANDOM_ACTION_SHARE) -> Observations:
    """``count`` observations from seeded episodes of ``task``, oracle-labelled for every query."""
    if count < 1:
        raise CerlError("need at least one observation")
    env = make_env(task, image_size=image_size)
    try:
        policy = _oracle_tree_policy(env, tree)
        rng = np.random.default_rng(seed_base)
        images = np.empty((count, image_size, image_size, 3), np.uint8)
        labels = np.zeros((count, len(vocabulary)), bool)
        mask = np.zeros((count, len(vocabulary)), bool)
        answerable = [q in env.ORACLE for q in vocabulary]
        n, episode = 0, 0
        while n < count:
            seed = seed_base + episode
            if seed >= SEED_LIMIT:
                raise CerlError(f"rollout seeds must stay below {SEED_LIMIT} (the evaluation seeds); "
                                f"seed base {seed_base} and {count} observations run past it")
            obs, _ = env.reset(seed=seed)
            episode += 1
            for _ in range(MAX_EPISODE_STEPS):
                images[n] = obs
                for j, query in enumerate(vocabulary):
                    if answerable[j]:
                        labels[n, j] = env.answer(query)
                        mask[n, j] = True
                n += 1
                if n >= count:
                    break
                action = policy() if policy is not None and rng.random() >= random_share else None
                if action is None:
                    action = int(rng.integers(env.action_space.n))
                obs, _, terminated, truncated, _ = env.step(action)
                if terminated or truncated:
                    break
    finally:
        env.close()
    what = "tree+oracle policy with random actions" if policy else "random actions"
    return Observations(images, labels, mask,
                        f"rollouts of {task} ({what}, seeds {seed_base}..{seed_base + episode - 1})")


def _oracle_tree_policy(env, tree: TreeSpec | None):
    """A function giving the tree's greedy action with the oracle answering, or None if it cannot."""
    if tree is None or any(q not in env.ORACLE for q in tree.vocabulary):
        return None
    try:
        index = {label: env.action_index(label) for label in tree.actions}
    except CerlError:
        return None
    executor = Executor(tree)
    vocabulary = tree.vocabulary

    def act() -> int | None:
        try:
            return index[executor.tick(lambda qid: env.answer(vocabulary[qid])).action]
        except (TickError, UnknownQueryError):
            return None

    return act


def find_label_store(checkpoint_path: str | Path) -> Path | None:
    path = Path(checkpoint_path).parent / LABEL_STORE_NAME
    return path if path.is_file() else None


def label_store_observations(path: str | Path, vocabulary: Sequence[str], image_size: int) -> Observations:
    """The store's labelled images (one row per distinct image), labels where bought.

    Raises :class:`CerlError` when the store cannot be used for this model (another image size,
    no label for any of the model's queries, unreadable).
    """
    from training.label_store import LabelStore  # training's module; imported only when a store exists

    with LabelStore.open(path) as store:
        images, queries, values = store.dataset()
    images = np.asarray(images)
    if len(images) == 0:
        raise CerlError(f"{path}: the label store is empty")
    if images.shape[1:] != (image_size, image_size, 3):
        raise CerlError(f"{path}: the label store's images are {images.shape[1]}x{images.shape[2]}, "
                        f"the model takes {image_size}x{image_size}")
    column = {q: j for j, q in enumerate(vocabulary)}
    row_of: dict[bytes, int] = {}
    rows: list[int] = []
    for i in range(len(images)):
        key = hashlib.sha256(images[i].tobytes()).digest()
        rows.append(row_of.setdefault(key, len(row_of)))
    first = np.zeros(len(row_of), np.int64)
    for i, r in reversed(list(enumerate(rows))):
        first[r] = i
    labels = np.zeros((len(row_of), len(vocabulary)), bool)
    mask = np.zeros_like(labels)
    for i, (query, value) in enumerate(zip(queries, np.asarray(values).astype(bool))):
        j = column.get(str(query))
        if j is not None:
            labels[rows[i], j] = value
            mask[rows[i], j] = True
    keep = mask.any(axis=1)
    if not keep.any():
        raise CerlError(f"{path}: the label store has no label for any of the model's queries")
    return Observations(np.ascontiguousarray(images[first[keep]]), labels[keep], mask[keep],
                        f"label store {path}")


def gather_observations(checkpoint_path: str | Path, *, task: str, image_size: int, vocabulary: Sequence[str],
                        tree: TreeSpec | None, parity_count: int, calibration_count: int = 0,
                        use_store: bool = True) -> tuple[Observations, Observations | None, list[str]]:
    """(evaluation set, calibration set or None, notes): disjoint sets, store first, else rollouts.

    With a label store, its distinct images are shuffled (seeded) and split: calibration takes
    its share first (at most half), evaluation the rest. Without one, the two sets come from
    separate seed blocks (``CALIBRATION_SEED_BASE`` and ``PARITY_SEED_BASE``).
    """
    notes: list[str] = []
    store = find_label_store(checkpoint_path) if use_store else None
    if store is not None:
        try:
            obs = label_store_observations(store, vocabulary, image_size)
            if len(obs) < MIN_STORE_IMAGES:
                raise CerlError(f"{store}: only {len(obs)} labelled images (fewer than {MIN_STORE_IMAGES})")
        except ImportError as exc:
            notes.append(f"label store {store} not read (training.label_store unavailable: {exc}); using rollouts")
        except (CerlError, sqlite3.Error) as exc:
            notes.append(f"label store not used ({str(exc).splitlines()[0]}); using rollouts")
        else:
            order = np.random.default_rng(0).permutation(len(obs))
            n_cal = min(calibration_count, len(obs) // 2) if calibration_count else 0
            calibration = obs.take(order[:n_cal]) if n_cal else None
            evaluation = obs.take(order[n_cal:n_cal + parity_count])
            return evaluation, calibration, notes
    if not task:
        raise CerlError(f"{checkpoint_path}: the checkpoint names no task and no label store sits next to it; "
                        "pass --env TASK for the observations")
    evaluation = rollout_observations(task, image_size, vocabulary, parity_count,
                                      seed_base=PARITY_SEED_BASE, tree=tree)
    calibration = (rollout_observations(task, image_size, vocabulary, calibration_count,
                                        seed_base=CALIBRATION_SEED_BASE, tree=tree)
                   if calibration_count else None)
    return evaluation, calibration, notes
