"""Early stopping: on BC's validation scores (:class:`EarlyStopping`) and on PPO's evaluations
(:class:`EvaluationStopping`, which reuses the first for its "best model" and patience).

The two questions get different answers on purpose. The kept weights are those of the best
epoch by the full score (with ``select="accuracy"``: the highest accuracy, ties broken by the
lower loss). Patience, though, counts only *improvements that matter*: a higher validation
accuracy (``select="accuracy"``), or a loss lower by more than ``min_delta`` (``select="loss"``).

Counting the loss tie-break as progress never stopped a fit that had reached 100% validation
accuracy: the loss keeps falling as the model grows more confident on pairs it already gets
right (NumberLine BC: 100% at epoch 27, and patience 30 was reset every epoch until epoch 100).
Like SB3's ``StopTrainingOnNoModelImprovement``, a stop is "no new best for ``patience``
evaluations", but the loss alone no longer counts as a new best once the accuracy has stalled.
"""

from __future__ import annotations

from dataclasses import dataclass, field

ACCURACY_TOLERANCE = 1e-9
"""Accuracies closer than this are equal (they are multiples of 1 / validation rows)."""


@dataclass
class EarlyStopping:
    """Feed :meth:`update` one validation result per epoch; it says whether to keep and whether to stop."""

    patience: int
    """Stop after this many epochs in a row without an improvement that counts."""
    select: str = "accuracy"
    """``accuracy`` (ties broken by the lower loss) or ``loss``."""
    min_delta: float = 0.0
    """With ``select="loss"``: how much lower the loss must be to count as an improvement."""
    floor: float | None = None
    """If given, the patience starts at the first epoch whose accuracy beats it (the per-query base
    rates' validation accuracy, :func:`training.supervised.base_rate_accuracy`): a fit that still
    answers every query with its majority answer has not started to read the images, however long
    it takes to leave that plateau (FrozenLake 8x8 at 3,000 labels: 20 to more than 30 epochs)."""
    best_epoch: int = field(default=0, init=False)
    """Epoch of the weights to keep (0 before the first update)."""
    improved_epoch: int = field(default=0, init=False)
    """Last epoch that reset the patience."""
    _best: tuple[float, float] | None = field(default=None, init=False, repr=False)  # (accuracy, loss) kept
    _bar: float | None = field(default=None, init=False, repr=False)  # the score an improvement must beat
    _above_floor: bool = field(default=False, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.select not in ("accuracy", "loss"):
            raise ValueError(f"select must be 'accuracy' or 'loss', got {self.select!r}")
        if self.patience < 1:
            raise ValueError(f"patience must be >= 1, got {self.patience}")

    def update(self, epoch: int, accuracy: float, loss: float) -> tuple[bool, bool]:
        """(keep these weights, stop now) after ``epoch``'s validation ``accuracy`` and ``loss``."""
        keep = self._better(accuracy, loss)
        if keep:
            self._best, self.best_epoch = (accuracy, loss), epoch
        if self._counts(accuracy, loss):
            self.improved_epoch = epoch
            self._bar = accuracy if self.select == "accuracy" else loss
        if self.floor is not None and not self._above_floor:
            self._above_floor = accuracy > self.floor + ACCURACY_TOLERANCE
            if not self._above_floor:
                self.improved_epoch = epoch  # still on the plateau: the patience has not started
        return keep, epoch - self.improved_epoch >= self.patience

    def _better(self, accuracy: float, loss: float) -> bool:
        if self._best is None:
            return True
        best_acc, best_loss = self._best
        if self.select == "loss":
            return loss < best_loss
        if accuracy > best_acc + ACCURACY_TOLERANCE:
            return True
        return accuracy >= best_acc - ACCURACY_TOLERANCE and loss < best_loss

    def _counts(self, accuracy: float, loss: float) -> bool:
        if self._bar is None:
            return True
        if self.select == "loss":
            return loss < self._bar - self.min_delta
        return accuracy > self._bar + ACCURACY_TOLERANCE


STOP_REASONS = ("success_threshold", "no_improvement")
"""Why :class:`EvaluationStopping` ended an RL phase (the ``stop/reason`` metric, ``report.json``'s ``stop_reason``)."""


@dataclass
class EvaluationStopping:
    """When to end PPO early, from its greedy evaluations: SB3's two stopping callbacks in one.

    - ``success_threshold`` (a fraction, like SB3's ``StopTrainingOnRewardThreshold``): stop once
      ``consecutive`` evaluations in a row reach it. One evaluation of 100 episodes can touch a
      threshold by luck; asking for several in a row trades env steps for a steadier policy.
    - ``patience`` (SB3's ``StopTrainingOnNoModelImprovement``): stop after this many evaluations
      without a new best. "Best" is :class:`EarlyStopping`'s rule with the success rate as the
      accuracy and the decision error as the loss: the best model has the highest success rate,
      ties broken by the higher decision accuracy, and only a higher success rate resets the patience.

    Feed :meth:`update` every evaluation of the RL phase, in order; ``None`` switches a rule off.
    """

    success_threshold: float | None = None
    """Success rate in [0, 1] to reach (``None``: no threshold)."""
    consecutive: int = 1
    """Evaluations in a row at or above ``success_threshold`` needed to stop."""
    patience: int | None = None
    """Evaluations without a new best model before stopping (``None``: no patience)."""
    reason: str | None = field(default=None, init=False)
    """One of :data:`STOP_REASONS` once a rule fired, else ``None``."""
    stopped_at: int | None = field(default=None, init=False)
    """The iteration of the evaluation that stopped the run."""
    best_iteration: int | None = field(default=None, init=False)
    """Iteration of the best evaluation so far (the rule above)."""
    evaluations: list[tuple[int, float, float]] = field(default_factory=list, init=False)
    """Every ``(iteration, success_rate, decision_accuracy)`` fed so far: :meth:`replay` rebuilds from it."""
    _streak: int = field(default=0, init=False, repr=False)
    _best: EarlyStopping | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.success_threshold is not None and not 0.0 <= self.success_threshold <= 1.0:
            raise ValueError(f"the success threshold must be in [0, 1], got {self.success_threshold}")
        if self.consecutive < 1:
            raise ValueError(f"consecutive evaluations must be >= 1, got {self.consecutive}")
        # EarlyStopping counts "epochs": here the number of evaluations so far, so that its patience
        # is in evaluations whatever the evaluation interval
        self._best = EarlyStopping(self.patience if self.patience is not None else 1)

    @property
    def active(self) -> bool:
        return self.success_threshold is not None or self.patience is not None

    def update(self, iteration: int, success_rate: float, decision_accuracy: float) -> str | None:
        """The stop reason after the evaluation at ``iteration``, or ``None`` to go on."""
        if self.reason is not None:
            return self.reason
        self.evaluations.append((int(iteration), float(success_rate), float(decision_accuracy)))
        error = 1.0 - decision_accuracy if decision_accuracy == decision_accuracy else 0.0  # NaN: ungraded
        keep, no_progress = self._best.update(len(self.evaluations), success_rate, error)
        if keep:
            self.best_iteration = int(iteration)
        reached = self.success_threshold is not None and success_rate >= self.success_threshold - ACCURACY_TOLERANCE
        self._streak = self._streak + 1 if reached else 0
        if self.success_threshold is not None and self._streak >= self.consecutive:
            self.reason = "success_threshold"
        elif self.patience is not None and no_progress:
            self.reason = "no_improvement"
        if self.reason is not None:
            self.stopped_at = int(iteration)
        return self.reason

    def replay(self, evaluations) -> "EvaluationStopping":
        """Feed saved :attr:`evaluations` again (``--resume``): the same decisions, the same state."""
        for iteration, success_rate, decision_accuracy in evaluations:
            self.update(iteration, success_rate, decision_accuracy)
        return self
