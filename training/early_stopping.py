"""Early stopping on validation scores: which epoch's weights to keep, and when to stop.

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
    best_epoch: int = field(default=0, init=False)
    """Epoch of the weights to keep (0 before the first update)."""
    improved_epoch: int = field(default=0, init=False)
    """Last epoch that reset the patience."""
    _best: tuple[float, float] | None = field(default=None, init=False, repr=False)  # (accuracy, loss) kept
    _bar: float | None = field(default=None, init=False, repr=False)  # the score an improvement must beat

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
