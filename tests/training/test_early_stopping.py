"""Early stopping on synthetic (accuracy, loss) epochs: which weights are kept and when it stops."""

import pytest

from training.early_stopping import EarlyStopping


def run(epochs, patience, select="accuracy", min_delta=0.0, floor=None):
    """(kept epoch, epochs run) over scripted (accuracy, loss) validation results."""
    stopper = EarlyStopping(patience, select, min_delta, floor=floor)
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


def test_a_floor_holds_the_patience_until_the_accuracy_leaves_the_base_rates():
    # FrozenLake 8x8's shape at 3,000 labels: 35 epochs on the per-query base rates (0.822, the
    # loss wobbling), then the images start to count
    plateau = [(0.822, 0.47 - 0.001 * (e % 3)) for e in range(35)]
    rise = [(0.85 + 0.002 * e, 0.3) for e in range(20)] + [(0.88, 0.3)] * 45
    assert run(plateau + rise, patience=30) == (3, 31)  # Table 5: stops on the plateau, keeps a base-rate fit
    kept, ran = run(plateau + rise, patience=30, floor=0.822)
    assert (kept, ran) == (55, 85)  # patience from epoch 36, the best epoch 55 + 30
    assert run(plateau, patience=30, floor=0.822)[1] == 35  # never leaves it: runs to the last epoch
    # a fit that leaves the plateau at once stops exactly as without the floor
    assert run(rise, patience=10, floor=0.822) == run(rise, patience=10)


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="select"):
        EarlyStopping(3, "f1")
    with pytest.raises(ValueError, match="patience"):
        EarlyStopping(0)
