import numpy as np
import pytest
import torch

from cerl_deploy.tree import TreeSpec
from conftest import TREES
from training.experts import LabelingSession, OracleExpert
from training.imitation import DaggerConfig, collect_expert_episodes, dagger_beta, run_dagger
from training.label_store import LabelStore
from training.model import ClassifierConfig, ConditionClassifier
from training.supervised import LabeledPairs, SupervisedConfig, fit_supervised

FROZENLAKE = TreeSpec.load(TREES / "frozenlake.json")


def test_beta_schedule():
    cfg = DaggerConfig(quota=10, beta0=1.0, alpha=0.95)
    assert [round(dagger_beta(cfg, i), 6) for i in range(3)] == [1.0, 0.95, 0.9025]
    assert dagger_beta(DaggerConfig(beta0=2.0, alpha=0.5), 0) == 1.0  # capped at 1


def test_dagger_spends_exactly_the_budget_in_quota_sized_iterations(tmp_path):
    torch.manual_seed(0)
    model = ConditionClassifier(ClassifierConfig(vocab_size=len(FROZENLAKE.vocabulary), image_size=16))
    with LabelStore.open(tmp_path / "labels.sqlite") as store:
        session = LabelingSession(OracleExpert(), store, budget=95)
        records = []
        pairs, stats = run_dagger(model, "frozenlake-4x4", FROZENLAKE, session, DaggerConfig(quota=30),
                                  SupervisedConfig(epochs=1), image_size=16, seed=0, precision="fp32",
                                  on_iteration=records.append)
        assert session.spent == store.count() == 95
    assert [r["labels_spent"] for r in records] == [30, 60, 90, 95]
    assert [r["beta"] for r in records] == [dagger_beta(DaggerConfig(), i) for i in range(4)]
    assert len(pairs) >= 95  # every labelled visit is kept, repeats of a stored pair included
    assert not stats.stopped_idle


def test_bc_collection_keeps_successful_episodes_and_stops_at_the_budget(tmp_path):
    spec = TreeSpec.load(TREES / "blackjack.json")
    with LabelStore.open(tmp_path / "labels.sqlite") as store:
        session = LabelingSession(OracleExpert(), store, budget=200)
        pairs, stats = collect_expert_episodes("blackjack", spec, session, image_size=16, seed=0)
        assert session.spent == 200
        assert 0 < stats.successful_episodes < stats.episodes  # Blackjack loses most hands
        assert len(pairs) < 200  # labels of lost hands are bought but not kept
        # A replay with the same seed finds every label in the store and pays nothing.
        again, _ = collect_expert_episodes("blackjack", spec, LabelingSession(OracleExpert(), store, 200), 16, seed=0)
        assert session.spent == 200 and np.array_equal(again.labels, pairs.labels)


def test_collection_stops_when_a_small_task_has_no_new_pairs(tmp_path):
    spec = TreeSpec.load(TREES / "numberline.json")
    with LabelStore.open(tmp_path / "labels.sqlite") as store:
        session = LabelingSession(OracleExpert(), store, budget=1000)
        _, stats = collect_expert_episodes("numberline", spec, session, image_size=16, seed=0, max_idle_episodes=20)
        assert stats.stopped_idle and session.spent < 100  # 30 states x 2 queries at most


def test_early_stopping_keeps_the_best_epoch():
    rng = np.random.default_rng(0)
    pairs = LabeledPairs(rng.integers(0, 256, (40, 16, 16, 3), dtype=np.uint8), rng.integers(0, 2, 40), rng.random(40) < 0.5)
    model = ConditionClassifier(ClassifierConfig(vocab_size=2, image_size=16))
    result = fit_supervised(model, pairs, SupervisedConfig(epochs=50, patience=3, lr=0.0), rng, "fp32")
    # lr 0: the validation loss never improves after epoch 1, so training stops 3 epochs later.
    assert (result.best_epoch, result.epochs_run) == (1, 4)
    assert result.sizes == (32, 4, 4)


@pytest.mark.parametrize("select, best_epoch", [("accuracy", 4), ("loss", 2)])
def test_best_epoch_by_validation_accuracy_or_loss(monkeypatch, select, best_epoch):
    import training.supervised as supervised

    # (loss, accuracy) per validation pass: the loss bottoms out at epoch 2, the accuracy peaks at 4
    # (epoch 3 ties epoch 2's accuracy with a higher loss, so it is not better).
    scripted = iter([(0.5, 0.70), (0.3, 0.80), (0.4, 0.80), (0.6, 0.90), (0.7, 0.85), (0.8, 0.85), (0.9, 0.85),
                     (1.0, 0.85), (1.0, 0.85)])
    monkeypatch.setattr(supervised, "evaluate_pairs", lambda *a, **k: next(scripted))
    rng = np.random.default_rng(0)
    pairs = LabeledPairs(rng.integers(0, 256, (40, 16, 16, 3), dtype=np.uint8), rng.integers(0, 2, 40), rng.random(40) < 0.5)
    model = ConditionClassifier(ClassifierConfig(vocab_size=2, image_size=16))
    result = fit_supervised(model, pairs, SupervisedConfig(epochs=7, patience=10, lr=1e-3, select=select), rng, "fp32")
    assert result.best_epoch == best_epoch and result.epochs_run == 7


def test_unknown_selection_metric_is_refused():
    with pytest.raises(ValueError, match="select"):
        SupervisedConfig(select="f1")
