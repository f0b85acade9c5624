import numpy as np
import pytest
import torch

from cerl_deploy.tree import TreeSpec
from tests.helpers.trees import TREES
from cerl_deploy.experts.oracle import OracleExpert
from training.experts import LabelingSession
from training.imitation import DaggerConfig, collect_expert_episodes, dagger_beta, run_dagger
from training.label_store import LabelStore
from training.model import ClassifierConfig, ConditionClassifier
from training.supervised import GrowingSplit, LabeledPairs, SupervisedConfig, fit_supervised, split_811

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


def test_dagger_never_validates_on_a_row_it_trained_on(tmp_path, monkeypatch):
    import training.imitation as imitation

    splits = []  # (train rows, validation rows) of each iteration's refit

    def recording_fit(model, pairs, cfg, rng, precision, split):
        train, val, _ = split.indices(len(pairs), rng)  # what fit_supervised will be handed
        splits.append((set(train.tolist()), set(val.tolist())))
        return fit_supervised(model, pairs, cfg, rng, precision, split=split)

    monkeypatch.setattr(imitation, "fit_supervised", recording_fit)
    model = ConditionClassifier(ClassifierConfig(vocab_size=len(FROZENLAKE.vocabulary), image_size=16))
    with LabelStore.open(tmp_path / "labels.sqlite") as store:
        session = LabelingSession(OracleExpert(), store, budget=120)
        run_dagger(model, "frozenlake-4x4", FROZENLAKE, session, DaggerConfig(quota=40), SupervisedConfig(epochs=1),
                   image_size=16, seed=0, precision="fp32")
    assert len(splits) == 3
    trained: set[int] = set()
    for train, val in splits:
        assert val and not val & (trained | train)
        assert trained <= train  # a training row stays one
        trained |= train


def test_growing_split_is_the_plain_split_then_splits_each_new_part():
    split, rng, reference = GrowingSplit(), np.random.default_rng(3), np.random.default_rng(3)
    first = split.indices(30, rng)
    for got, want in zip(first, split_811(30, reference)):
        assert np.array_equal(got, want)  # BC's split, row order included
    after = split.indices(50, rng)
    new = split_811(20, reference)
    for old, got, added in zip(first, after, new):
        assert np.array_equal(got, np.concatenate([old, added + 30]))
    assert sorted(np.concatenate(after).tolist()) == list(range(50))
    with pytest.raises(ValueError, match="shrank"):
        split.indices(40, rng)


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


class CountingOracle(OracleExpert):
    """The oracle, recording the size of every batch it is asked."""

    def __init__(self):
        super().__init__()
        self.batches: list[int] = []

    def answer(self, requests):
        self.batches.append(len(requests))
        return super().answer(requests)


def test_parallel_episodes_hand_the_expert_one_batch_per_round(tmp_path):
    stores = {}
    for parallel in (1, 4):
        with LabelStore.open(tmp_path / f"labels{parallel}.sqlite") as store:
            expert = CountingOracle()
            session = LabelingSession(expert, store, budget=150)
            pairs, stats = collect_expert_episodes("frozenlake-4x4", FROZENLAKE, session, 16, seed=0, parallel=parallel)
            assert session.spent == store.count() == stats.labels_bought == 150  # the budget, exactly
            images, queries, labels = store.dataset(expert.name)
            stored = {(LabelStore.image_key(i), q): bool(l) for i, q, l in zip(images, queries, labels)}
            kept = {(LabelStore.image_key(i), FROZENLAKE.vocabulary[q]): bool(l)
                    for i, q, l in zip(pairs.images, pairs.query_ids, pairs.labels)}
            assert kept.items() <= stored.items()  # every kept pair is a stored label, unchanged
            stores[parallel] = (expert.batches, stats)
    (sequential, _), (lockstep, stats) = stores[1], stores[4]
    assert max(sequential) == 1 and max(lockstep) == 4
    assert sum(lockstep) >= 150 and len(lockstep) < len(sequential) / 2  # far fewer rounds for the same labels
    assert stats.successful_episodes > 4


@pytest.mark.parametrize("budget", [40, 400])
def test_lockstep_narrows_near_the_end_of_the_budget(tmp_path, budget):
    kept = []
    for parallel in (1, 8):
        with LabelStore.open(tmp_path / f"labels{parallel}.sqlite") as store:
            session = LabelingSession(OracleExpert(), store, budget=budget)
            _, stats = collect_expert_episodes("frozenlake-4x4", FROZENLAKE, session, 16, seed=1, parallel=parallel)
            kept.append(stats.pairs_kept)
    # eight episodes cut at the end would lose about 8 x 15 labels; narrowing keeps what one at a time keeps
    assert kept[1] >= 0.9 * kept[0] > 0


def test_parallel_collection_is_deterministic_and_replays_for_free(tmp_path):
    spec = TreeSpec.load(TREES / "blackjack.json")
    with LabelStore.open(tmp_path / "labels.sqlite") as store:
        first, _ = collect_expert_episodes("blackjack", spec, LabelingSession(OracleExpert(), store, 120), 16, 0, parallel=3)
        session = LabelingSession(OracleExpert(), store, 120)
        again, _ = collect_expert_episodes("blackjack", spec, session, 16, 0, parallel=3)
        assert session.spent == 120 and store.count() == 120  # nothing bought the second time
    for name in ("images", "query_ids", "labels"):
        assert np.array_equal(getattr(first, name), getattr(again, name))


def test_parallel_collection_finds_every_pair_of_a_small_task(tmp_path):
    spec = TreeSpec.load(TREES / "numberline.json")
    found = []
    for parallel in (1, 5):
        with LabelStore.open(tmp_path / f"labels{parallel}.sqlite") as store:
            session = LabelingSession(OracleExpert(), store, budget=1000)
            _, stats = collect_expert_episodes("numberline", spec, session, 16, seed=0, parallel=parallel,
                                               max_idle_episodes=20)
            assert stats.stopped_idle
            images, queries, labels = store.dataset("oracle")
            found.append({(LabelStore.image_key(i), q, bool(l)) for i, q, l in zip(images, queries, labels)})
    assert found[0] == found[1]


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


def test_resumed_dagger_refits_the_learner_first_and_keeps_the_quota_boundaries(tmp_path, monkeypatch):
    import training.imitation as imitation
    from training.train import _store_pairs

    fits = []  # labels spent when each refit starts

    def recording_fit(model, pairs, cfg, rng, precision, split):
        fits.append(session.spent)
        return fit_supervised(model, pairs, cfg, rng, precision, split=split)

    monkeypatch.setattr(imitation, "fit_supervised", recording_fit)
    cfg, sup = DaggerConfig(quota=30), SupervisedConfig(epochs=1)
    with LabelStore.open(tmp_path / "labels.sqlite") as store:
        session = LabelingSession(OracleExpert(), store, budget=45)  # a run killed part-way into iteration 1
        run_dagger(ConditionClassifier(ClassifierConfig(vocab_size=len(FROZENLAKE.vocabulary), image_size=16)),
                   "frozenlake-4x4", FROZENLAKE, session, cfg, sup, image_size=16, seed=0, precision="fp32")
        fits.clear()
        session = LabelingSession(OracleExpert(), store, budget=95)
        records = []
        run_dagger(ConditionClassifier(ClassifierConfig(vocab_size=len(FROZENLAKE.vocabulary), image_size=16)),
                   "frozenlake-4x4", FROZENLAKE, session, cfg, sup, image_size=16, seed=0, precision="fp32",
                   on_iteration=records.append, initial=_store_pairs(session, FROZENLAKE))
    assert fits[0] == 45  # the fresh learner is fitted on the stored 45 labels before it acts
    assert [r["labels_spent"] for r in records] == [60, 90, 95]
    assert [r["iteration"] for r in records] == [1, 2, 3]


def test_a_learner_driven_dagger_labels_what_the_learners_traversal_visits(tmp_path, monkeypatch):
    """beta0 = 0: the learner acts at every tick and the expert labels what its traversal visited.
    A learner answering False everywhere visits the four "non-hole" queries and never a "path"
    query, which the expert's own traversal (beta0 = 1) reaches on nearly every tick."""
    import training.imitation as imitation
    from cerl_deploy.executor import Executor

    vocab = FROZENLAKE.vocabulary
    monkeypatch.setattr(imitation, "learner_probs", lambda model, obs: np.zeros(len(vocab)))
    all_false = {vocab[v.query_id] for v in Executor(FROZENLAKE).tick_probs(np.zeros(len(vocab))).visits}
    assert len(all_false) == 4 and all("non-hole" in q for q in all_false)
    bought = {}
    for beta0 in (0.0, 1.0):
        model = ConditionClassifier(ClassifierConfig(vocab_size=len(vocab), image_size=16))
        with LabelStore.open(tmp_path / f"labels-{beta0}.sqlite") as store:
            session = LabelingSession(OracleExpert(), store, budget=16)  # the learner's episodes end at the step limit
            records = []
            run_dagger(model, "frozenlake-4x4", FROZENLAKE, session, DaggerConfig(quota=8, beta0=beta0, alpha=1.0),
                       SupervisedConfig(epochs=1), image_size=16, seed=0, precision="fp32",
                       on_iteration=records.append)
            assert [r["beta"] for r in records] == [beta0, beta0] and store.count() == 16
            bought[beta0] = {row.query for row in store.iter_rows()}
    assert bought[0.0] == all_false
    assert bought[1.0] - all_false  # the expert's ticks go on to the path queries


def test_dagger_repeats_once_adds_a_stuck_learners_state_once_per_episode(tmp_path, monkeypatch):
    """A learner answering False everywhere stands still on FrozenLake until the step limit: Algorithm
    2's aggregate (keep) holds its first state once per step, --dagger-repeats once holds it once."""
    import training.imitation as imitation

    vocab = FROZENLAKE.vocabulary
    monkeypatch.setattr(imitation, "learner_probs", lambda model, obs: np.zeros(len(vocab)))
    kept = {}
    for repeats in ("keep", "once"):
        model = ConditionClassifier(ClassifierConfig(vocab_size=len(vocab), image_size=16))
        with LabelStore.open(tmp_path / f"labels-{repeats}.sqlite") as store:
            session = LabelingSession(OracleExpert(), store, budget=16)
            pairs, stats = run_dagger(model, "frozenlake-4x4", FROZENLAKE, session,
                                      DaggerConfig(quota=8, beta0=0.0, alpha=1.0, repeats=repeats),
                                      SupervisedConfig(epochs=1), image_size=16, seed=0, precision="fp32")
            assert store.count() == 16
        distinct = {(image.tobytes(), int(q)) for image, q in zip(pairs.images, pairs.query_ids)}
        kept[repeats] = (len(pairs), len(distinct), stats.env_steps)
    (keep, keep_distinct, steps), (once, once_distinct, _) = kept["keep"], kept["once"]
    assert keep == 4 * steps and keep_distinct == 16  # the 4 visited queries at every step
    assert once == once_distinct == 16
