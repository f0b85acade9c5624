"""Supervised learning on expert labels: the BC fit, DAgger's update and the ER loss term.

The data are (image, query, label) triples (the expert dataset D_sup). The loss is the mean
cross-entropy of the classifier's (FAILURE, SUCCESS) logits for that query against the label.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from training.device import device_of
from training.early_stopping import EarlyStopping
from training.model import ConditionClassifier
from training.precision import autocast


@dataclass
class LabeledPairs:
    """(image, query id, label) rows; all arrays share the first axis."""

    images: np.ndarray  # uint8 [N, H, W, 3]
    query_ids: np.ndarray  # int64 [N]
    labels: np.ndarray  # bool [N]

    def __len__(self) -> int:
        return len(self.labels)

    def take(self, index: np.ndarray) -> "LabeledPairs":
        return LabeledPairs(self.images[index], self.query_ids[index], self.labels[index])

    def draw(self, rng: np.random.Generator, size: int) -> "LabeledPairs":
        """``size`` rows drawn uniformly with replacement (an ER batch)."""
        return self.take(rng.integers(0, len(self), size=size))

    @classmethod
    def from_rows(cls, rows: list[tuple[np.ndarray, int, bool]]) -> "LabeledPairs":
        """From ``(image, query id, label)`` tuples (at least one)."""
        return cls(np.stack([r[0] for r in rows]), np.array([r[1] for r in rows], dtype=np.int64),
                   np.array([r[2] for r in rows], dtype=bool))

    @classmethod
    def concat(cls, parts: list["LabeledPairs"]) -> "LabeledPairs":
        return cls(np.concatenate([p.images for p in parts]), np.concatenate([p.query_ids for p in parts]),
                   np.concatenate([p.labels for p in parts]))


@dataclass
class SharedPairs:
    """ER's pairs in two parts, ``extra`` drawn for a fixed ``share`` of every batch (``--loop-share``):
    a few hundred pairs of the learner's loops would otherwise be a few percent of a batch drawn
    from thousands of D_sup's, and ER would not fit them (docs/results.md)."""

    base: LabeledPairs
    extra: LabeledPairs
    share: float

    def __len__(self) -> int:
        return len(self.base) + len(self.extra)

    def draw(self, rng: np.random.Generator, size: int) -> LabeledPairs:
        from_extra = int(round(size * self.share))
        return LabeledPairs.concat([self.base.draw(rng, size - from_extra), self.extra.draw(rng, from_extra)])


@dataclass(frozen=True)
class SupervisedConfig:
    """The paper's supervised settings (Table 5)."""

    batch_size: int = 64
    """Minibatch size."""
    epochs: int = 100
    """Maximum number of epochs."""
    patience: int = 30
    """Stop after this many epochs without a higher validation accuracy (``select="accuracy"``; the
    loss only breaks ties between the epochs kept) or a lower loss (``select="loss"``); the best
    weights are kept (:mod:`training.early_stopping`)."""
    patience_from: str = "start"
    """When the patience starts: ``start`` (Table 5: the first epoch) or ``above-base-rate`` (the
    first epoch whose validation accuracy beats the per-query base rates, so that a fit stuck on
    them for ``patience`` epochs goes on to ``epochs`` instead of stopping with the base rates)."""
    lr: float = 1e-4
    """Adam learning rate."""
    select: str = "accuracy"
    """Validation score of the best epoch: ``accuracy`` (ties broken by the lower loss) or ``loss``.

    The tree acts on greedy decisions, so accuracy is what matters; the validation loss starts
    rising on confident mistakes while the accuracy is still improving (BabyAI GoTo, 10,000
    labels: the lowest loss at epoch 4 with 82.9% accuracy, 88.0% by epoch 18)."""

    class_weight: str = "none"
    """``none`` (the paper's mean cross-entropy) or ``balanced``: each training row weighted by
    ``n_q / (2 n_{q,y})`` over the training rows of its query ``q`` with its label ``y``, so that
    both answers of every query weigh alike (a query whose expert answer is nearly always True
    otherwise learns "True"). Validation and early stopping stay unweighted."""
    augment: str = "none"
    """``none``; ``rot90``: each training image turned by a random multiple of 90 degrees (for tasks
    whose every answer survives that turn: BabyAI's top-down room, where offsets relative to the
    agent's heading turn with it; not FrozenLake, whose queries name screen directions);
    ``mirror``: one image in two mirrored left to right, its query swapped for ``query_mirror``'s
    (left for right); ``dihedral``: both, the room's eight symmetries; ``transpose``: one image in
    two mirrored over its main diagonal (rows for columns), its query swapped for ``query_mirror``'s
    (FrozenLake: right for down, left for up; start and goal stay in their corners)."""
    query_mirror: tuple[int, ...] | None = None
    """For the mirrors (``MIRROR_AUGMENTS``): query id -> the id whose answer the mirrored image has
    (the task's ``MIRROR_QUERIES``, or ``TRANSPOSE_QUERIES`` for ``transpose``, over the tree's
    vocabulary; set by :func:`training.train.train`)."""

    def __post_init__(self) -> None:
        if self.select not in ("accuracy", "loss"):
            raise ValueError(f"select must be 'accuracy' or 'loss', got {self.select!r}")
        if self.class_weight not in CLASS_WEIGHTS:
            raise ValueError(f"class_weight must be one of {CLASS_WEIGHTS}, got {self.class_weight!r}")
        if self.augment not in AUGMENTS:
            raise ValueError(f"augment must be one of {AUGMENTS}, got {self.augment!r}")
        if self.patience_from not in PATIENCE_FROM:
            raise ValueError(f"patience_from must be one of {PATIENCE_FROM}, got {self.patience_from!r}")


CLASS_WEIGHTS = ("none", "balanced")
PATIENCE_FROM = ("start", "above-base-rate")
AUGMENTS = ("none", "rot90", "mirror", "dihedral", "transpose")
MIRROR_QUERY_TABLES = {"mirror": "MIRROR_QUERIES", "dihedral": "MIRROR_QUERIES", "transpose": "TRANSPOSE_QUERIES"}
"""The augmentations that mirror images, each with the env class attribute that maps every query to
the query whose answer the mirrored state has."""
MIRROR_AUGMENTS = tuple(MIRROR_QUERY_TABLES)
ROTATION_INVARIANT_TASKS = ("babyai-goto", "babyai-pickup")
"""Built-in tasks whose answers all survive a 90-degree turn of the image (``augment="rot90"``)."""


def pair_logits(model: ConditionClassifier, images: np.ndarray | torch.Tensor, query_ids: np.ndarray | torch.Tensor) -> torch.Tensor:
    """Logits ``[B, 2]`` of each image for its own query."""
    device = device_of(model)
    logits, _ = model.pair_logits_and_value(torch.as_tensor(images, device=device), torch.as_tensor(query_ids, device=device))
    return logits.float()


def pair_cross_entropy(model: ConditionClassifier, pairs: LabeledPairs, weights: np.ndarray | None = None) -> torch.Tensor:
    """Mean cross-entropy against the expert labels (the L_ER term of CERL, and BC's loss);
    ``weights [V, 2]`` weighs each row by its (query, label) (:func:`balanced_weights`)."""
    logits = pair_logits(model, pairs.images, pairs.query_ids)
    labels = torch.as_tensor(pairs.labels, device=device_of(model)).long()
    if weights is None:
        return F.cross_entropy(logits, labels)
    row_weights = torch.as_tensor(weights[pairs.query_ids, pairs.labels.astype(np.int64)], dtype=torch.float32,
                                  device=labels.device)
    return (F.cross_entropy(logits, labels, reduction="none") * row_weights).sum() / row_weights.sum()


def balanced_weights(pairs: LabeledPairs, vocab_size: int) -> np.ndarray:
    """``[V, 2]``: ``n_q / (2 n_{q,y})`` per query and label (1 where a query has one answer only)."""
    counts = np.zeros((vocab_size, 2))
    np.add.at(counts, (pairs.query_ids, pairs.labels.astype(np.int64)), 1)
    totals = counts.sum(axis=1, keepdims=True)
    weights = np.where(counts > 0, totals / (2 * np.maximum(counts, 1)), 0.0)
    one_answer = (counts > 0).sum(axis=1) < 2
    weights[one_answer] = np.where(counts[one_answer] > 0, 1.0, 0.0)
    return weights


def base_rate_accuracy(train: LabeledPairs, val: LabeledPairs) -> float:
    """Accuracy on ``val`` of answering each query with its majority answer in ``train`` (False
    for a query ``train`` lacks, and on ties): what a fit scores before it reads the images."""
    if len(val) == 0:
        return float("nan")
    vocab = int(max(train.query_ids.max(initial=-1), val.query_ids.max(initial=-1))) + 1
    true_counts = np.bincount(train.query_ids, weights=train.labels, minlength=vocab)
    totals = np.bincount(train.query_ids, minlength=vocab)
    majority = true_counts * 2 > totals
    return float(np.mean(majority[val.query_ids] == val.labels))


def rotated(pairs: LabeledPairs, rng: np.random.Generator) -> LabeledPairs:
    """``pairs`` with each image turned by a random multiple of 90 degrees (square images)."""
    turns = rng.integers(0, 4, len(pairs))
    images = pairs.images.copy()
    for k in (1, 2, 3):
        index = np.flatnonzero(turns == k)
        if len(index):
            images[index] = np.rot90(pairs.images[index], k, axes=(1, 2))
    return LabeledPairs(images, pairs.query_ids, pairs.labels)


def mirrored(pairs: LabeledPairs, rng: np.random.Generator, query_mirror: tuple[int, ...]) -> LabeledPairs:
    """``pairs`` with each image, at random one in two, mirrored left to right and its query replaced
    by its mirror query (the answer stays: it is the mirror query's answer on the mirrored state)."""
    return _mirror_half(pairs, rng, query_mirror, lambda images: images[:, :, ::-1])


def transposed(pairs: LabeledPairs, rng: np.random.Generator, query_mirror: tuple[int, ...]) -> LabeledPairs:
    """``pairs`` with each image, at random one in two, mirrored over its main diagonal (square
    images) and its query replaced by its partner over that diagonal (the answer stays)."""
    return _mirror_half(pairs, rng, query_mirror, lambda images: images.transpose(0, 2, 1, 3))


def _mirror_half(pairs: LabeledPairs, rng: np.random.Generator, query_mirror: tuple[int, ...], mirror) -> LabeledPairs:
    flip = rng.random(len(pairs)) < 0.5
    images = pairs.images.copy()
    images[flip] = mirror(pairs.images[flip])
    query_ids = np.where(flip, np.asarray(query_mirror)[pairs.query_ids], pairs.query_ids)
    return LabeledPairs(images, query_ids, pairs.labels)


def split_811(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Shuffled train/validation/test indices in 8:1:1 proportions (validation and test >= 1 when n >= 3)."""
    order = rng.permutation(n)
    n_val = n_test = max(1, n // 10) if n >= 3 else 0
    return order[n_val + n_test:], order[:n_val], order[n_val:n_val + n_test]


class GrowingSplit:
    """Train/validation/test roles of rows, fixed once given, for data that grow by appending rows.

    DAgger refits on its aggregate after every iteration; re-splitting it each time put rows an
    earlier refit had trained on into validation, so early stopping compared epochs on memorised
    rows. Here the rows of each iteration are split 8:1:1 among themselves and keep their role;
    with one call this is BC's split.

    Rows, not distinct pairs, get roles, so two copies of a pair (an episode revisiting a state)
    may land on both sides. Giving every copy one role was tried: on FrozenLake 4x4 BC (1,130 rows,
    994 distinct pairs, four fits) it cost 3 points of success and 17 of decision accuracy, as the
    held-out 20% of distinct pairs are then never trained on.
    """

    def __init__(self) -> None:
        self._parts: tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]] = ([], [], [])
        self._rows = 0

    def indices(self, rows: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Indices of rows ``[0, rows)`` in train, validation and test; rows beyond the last call get roles first."""
        if rows < self._rows:
            raise ValueError(f"the data shrank from {self._rows} to {rows} rows; a split only grows")
        for part, index in zip(self._parts, split_811(rows - self._rows, rng)):
            part.append(index + self._rows)
        self._rows = rows
        return tuple(np.concatenate(part).astype(np.int64) for part in self._parts)


@torch.no_grad()
def evaluate_pairs(model: ConditionClassifier, pairs: LabeledPairs, precision: str, batch_size: int = 256) -> tuple[float, float]:
    """(mean cross-entropy, accuracy) of greedy decisions on ``pairs``."""
    if len(pairs) == 0:
        return float("nan"), float("nan")
    model.eval()
    loss, correct = 0.0, 0
    for start in range(0, len(pairs), batch_size):
        part = pairs.take(np.arange(start, min(start + batch_size, len(pairs))))
        with autocast(precision, device_of(model).type):
            logits = pair_logits(model, part.images, part.query_ids)
        labels = torch.as_tensor(part.labels, device=device_of(model)).long()
        loss += F.cross_entropy(logits, labels, reduction="sum").item()
        correct += int((logits.argmax(-1) == labels).sum())
    return loss / len(pairs), correct / len(pairs)


@dataclass
class FitResult:
    """Outcome of :func:`fit_supervised`."""

    epochs_run: int
    best_epoch: int
    best_val_loss: float
    val_accuracy: float  # of the kept (best) weights
    test_accuracy: float
    sizes: tuple[int, int, int]  # rows in train, validation, test
    history: list[dict[str, float]] = field(default_factory=list)


def fit_supervised(model: ConditionClassifier, pairs: LabeledPairs, cfg: SupervisedConfig, rng: np.random.Generator,
                   precision: str, on_epoch=None, split: GrowingSplit | None = None) -> FitResult:
    """Train on an 8:1:1 split with early stopping on validation (``cfg.select``); leaves the best weights in ``model``.

    Pass the same ``split`` to refits on data that grew by appending rows, so that rows keep their
    roles; the default is a fresh one.
    """
    split = split if split is not None else GrowingSplit()
    train_idx, val_idx, test_idx = split.indices(len(pairs), rng)
    train, val, test = pairs.take(train_idx), pairs.take(val_idx), pairs.take(test_idx)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    scored = val if len(val) else train  # what early stopping scores (tiny data: no validation rows)
    floor = base_rate_accuracy(train, scored) if cfg.patience_from == "above-base-rate" else None
    stopper = EarlyStopping(cfg.patience, cfg.select, floor=floor)
    best_loss, best_state, history = float("inf"), copy.deepcopy(model.state_dict()), []
    vocab_size = model.config.vocab_size
    weights = balanced_weights(train, vocab_size) if cfg.class_weight == "balanced" else None
    if cfg.augment in MIRROR_AUGMENTS and cfg.query_mirror is None:
        raise ValueError(f"augment {cfg.augment!r} needs the task's mirror queries (query_mirror)")
    epoch = 0
    for epoch in range(1, cfg.epochs + 1):
        model.train()
        order = rng.permutation(len(train))
        for start in range(0, len(train), cfg.batch_size):
            batch = train.take(order[start:start + cfg.batch_size])
            if cfg.augment in ("rot90", "dihedral"):
                batch = rotated(batch, rng)
            if cfg.augment in ("mirror", "dihedral"):
                batch = mirrored(batch, rng, cfg.query_mirror)
            if cfg.augment == "transpose":
                batch = transposed(batch, rng, cfg.query_mirror)
            with autocast(precision, device_of(model).type):
                loss = pair_cross_entropy(model, batch, weights)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        val_loss, val_acc = evaluate_pairs(model, scored, precision)
        history.append({"epoch": epoch, "val_loss": val_loss, "val_accuracy": val_acc})
        if on_epoch is not None:
            on_epoch(history[-1])
        keep, stop = stopper.update(epoch, val_acc, val_loss)
        if keep:
            best_loss, best_state = val_loss, copy.deepcopy(model.state_dict())
        if stop:
            break
    model.load_state_dict(best_state)
    _, val_acc = evaluate_pairs(model, scored, precision)
    _, test_acc = evaluate_pairs(model, test, precision)
    return FitResult(epoch, stopper.best_epoch, best_loss, val_acc, test_acc, (len(train), len(val), len(test)), history)
