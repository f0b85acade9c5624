"""The RL stopping rules on scripted evaluations: which evaluation stops the run, and why."""

import pytest

from training.early_stopping import EvaluationStopping


def first_stop(rule: EvaluationStopping, evaluations):
    """(iteration, reason) of the evaluation that stops ``rule``, or None; evaluations every 5 iterations."""
    for i, (success, accuracy) in enumerate(evaluations, 1):
        reason = rule.update(5 * i, success, accuracy)
        if reason is not None:
            return 5 * i, reason
    return None


# The demo's own curve (FrozenLake 4x4 CERL seed 0, main at bda000a): eval success every 5 iterations
DEMO = [0.78, 0.86, 0.91, 0.93, 0.93, 0.96, 0.95, 0.96, 0.96, 0.97, 0.97, 0.97, 0.98, 0.97, 0.98, 0.97,
        1.0, 1.0, 1.0, 0.99, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]


@pytest.mark.parametrize("threshold, consecutive, stop", [
    (0.95, 1, 30),    # the first evaluation at 95%
    (0.95, 3, 40),    # 30 (0.96), 35 (0.95), 40 (0.96)
    (1.0, 1, 85),
    (1.0, 3, 95),     # 85, 90, 95
    (1.0, 4, 120),    # 100 (0.99) breaks the run of 85-95: 105, 110, 115, 120
])
def test_the_threshold_stops_at_the_kth_evaluation_in_a_row_at_or_above_it(threshold, consecutive, stop):
    rule = EvaluationStopping(success_threshold=threshold, consecutive=consecutive)
    assert first_stop(rule, [(s, 0.9) for s in DEMO]) == (stop, "success_threshold")
    assert rule.stopped_at == stop


def test_a_threshold_never_reached_never_stops():
    assert first_stop(EvaluationStopping(success_threshold=1.0, consecutive=40), [(s, 0.9) for s in DEMO]) is None


@pytest.mark.parametrize("patience, stop, best", [
    (3, 45, 30),   # 0.96 at 30; 35 (0.95), 40 and 45 (0.96, a tie) do not rise
    (4, 105, 85),  # rises at 50 (0.97), 65 (0.98), 85 (1.0); then 90-105 cannot rise
])
def test_patience_counts_evaluations_without_a_higher_success_rate(patience, stop, best):
    rule = EvaluationStopping(patience=patience)
    assert first_stop(rule, [(s, 0.9) for s in DEMO]) == (stop, "no_improvement")
    assert rule.best_iteration == best


def test_the_best_model_breaks_success_ties_by_decision_accuracy_without_resetting_the_patience():
    evaluations = [(0.5, 0.80), (0.9, 0.85), (0.9, 0.95), (0.9, 0.90), (0.9, 0.97)]
    rule = EvaluationStopping(patience=3)
    assert first_stop(rule, evaluations) == (25, "no_improvement")  # 0.9 at eval 2, then 3 without a rise
    assert rule.best_iteration == 25  # the highest decision accuracy among the 0.9 evaluations


def test_the_threshold_fires_before_the_patience_when_both_hold_at_once():
    rule = EvaluationStopping(success_threshold=0.5, consecutive=2, patience=1)
    assert first_stop(rule, [(0.6, 0.9), (0.6, 0.9)]) == (10, "success_threshold")


def test_replay_rebuilds_the_same_decision_for_a_resumed_run():
    rule = EvaluationStopping(success_threshold=1.0, consecutive=4)
    first_stop(rule, [(s, 0.9) for s in DEMO[:20]])  # up to iteration 100: not stopped
    replayed = EvaluationStopping(success_threshold=1.0, consecutive=4).replay(rule.evaluations)
    rest = [(s, 0.9) for s in DEMO[20:]]
    for i, (success, accuracy) in enumerate(rest, 21):
        assert rule.update(5 * i, success, accuracy) == replayed.update(5 * i, success, accuracy)
    assert replayed.stopped_at == rule.stopped_at == 120


def test_no_rule_never_stops_and_bad_settings_are_refused():
    assert first_stop(EvaluationStopping(), [(1.0, 1.0)] * 50) is None
    with pytest.raises(ValueError, match="threshold"):
        EvaluationStopping(success_threshold=95)
    with pytest.raises(ValueError, match="consecutive"):
        EvaluationStopping(success_threshold=0.9, consecutive=0)
    with pytest.raises(ValueError, match="patience"):
        EvaluationStopping(patience=0)
