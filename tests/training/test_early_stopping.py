"""Early stopping on synthetic (accuracy, loss) epochs: which weights are kept and when it stops."""

import pytest

from training.early_stopping import EarlyStopping


def run(epochs, patience, select="accuracy", min_delta=0.0):
    """(kept epoch, epochs run) over scripted (accuracy, loss) validation results."""
    stopper = EarlyStopping(patience, select, min_delta)
    for epoch, (accuracy, loss) in enumerate(epochs, 1):
        _, stop = stopper.update(epoch, accuracy, loss)
        if stop:
            return stopper.best_epoch, epoch
    return stopper.best_epoch, len(epochs)


def test_a_falling_loss_at_full_accuracy_no_longer_resets_the_patience():
    # NumberLine's shape: 100% validation accuracy from epoch 27 while the loss keeps falling
    epochs = [(0.5 + 0.018 * e, 1.0 / e) for e in range(1, 27)] + [(1.0, 0.05 * 0.9 ** e) for e in range(74)]
    kept, ran = run(epochs, patience=30)
    assert ran == 27 + 30  # 30 epochs after the accuracy last rose, not all 100
    assert kept == ran  # the loss still picks the weights among the 100%-accuracy epochs: the lowest loss


def test_the_loss_breaks_ties_in_the_kept_weights_but_a_worse_loss_is_not_kept():
    epochs = [(0.8, 0.5), (0.9, 0.4), (0.9, 0.3), (0.9, 0.35), (0.85, 0.1), (0.9, 0.32)]
    assert run(epochs, patience=10) == (3, 6)
    # epochs 3-6 raise no accuracy: with patience 3 it stops at epoch 2 + 3 = 5
    assert run(epochs, patience=3) == (3, 5)


def test_a_rise_in_accuracy_resets_the_patience():
    epochs = [(0.5, 1.0), (0.5, 0.9), (0.6, 1.2), (0.6, 1.1), (0.6, 1.0), (0.6, 0.9)]
    assert run(epochs, patience=2) == (5, 5)  # the rise at epoch 3 bought 2 more epochs; 5 has the lowest loss at 0.6


def test_select_loss_counts_only_drops_larger_than_min_delta():
    epochs = [(0.5, 1.0), (0.5, 0.95), (0.5, 0.9), (0.5, 0.899), (0.5, 0.898), (0.5, 0.897)]
    assert run(epochs, patience=2, select="loss") == (6, 6)  # every drop counts with min_delta 0
    assert run(epochs, patience=2, select="loss", min_delta=0.01) == (5, 5)  # 0.9 was the last real drop


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="select"):
        EarlyStopping(3, "f1")
    with pytest.raises(ValueError, match="patience"):
        EarlyStopping(0)
