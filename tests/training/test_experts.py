"""Experts and the budgeted labelling session: exact budgets, free repeats, resumable spending."""

import numpy as np
import pytest

from cerl_deploy.tasks import make_env
from cerl_deploy.errors import CerlError, UnknownQueryError
from cerl_deploy.experts.base import Expert, ExpertAnswer, LabelRequest
from cerl_deploy.experts.oracle import OracleExpert
from training.experts import BudgetExhausted, LabelingSession
from training.label_store import LabelStore

LESS = "Is current position less than target?"
GREATER = "Is current position greater than target?"


class CountingOracle(OracleExpert):
    """An oracle that records how many labels it was asked for."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.asked = 0

    def answer(self, requests):
        self.asked += len(requests)
        return super().answer(requests)


def req(value, query="q", truth=True):
    return LabelRequest(np.full((4, 4, 3), value, np.uint8), query, oracle=lambda: truth)


@pytest.fixture
def store(tmp_path):
    with LabelStore.open(tmp_path / "labels.db") as s:
        yield s


def test_oracle_expert_satisfies_the_protocol():
    assert isinstance(OracleExpert(), Expert)
    assert OracleExpert().name == "oracle" and OracleExpert(noise=0.1).name == "oracle-noise0.1"


def test_repeats_are_free_within_a_call_and_across_calls(store):
    expert = CountingOracle()
    session = LabelingSession(expert, store, budget=10)
    assert session.label([req(1), req(1), req(1, truth=False)]) == [True, True, True]
    assert expert.asked == 1 and session.spent == 1
    assert session.label([req(1)]) == [True] and expert.asked == 1  # stored: no purchase
    session.label([req(2), req(1, "other")])  # a different image, a different query: one each
    assert expert.asked == 3 and session.spent == 3 and session.remaining == 7
    assert session.cost([req(1), req(2), req(3), req(3)]) == 1


def test_budget_exhausted_buys_nothing(store):
    expert = CountingOracle()
    session = LabelingSession(expert, store, budget=2)
    session.label([req(1)])
    with pytest.raises(BudgetExhausted, match="2 new labels needed from 'oracle', 1 of 2 remain"):
        session.label([req(1), req(2), req(3)])
    assert expert.asked == 1 and store.count() == 1 and store.lookup(req(2).image, "q", "oracle") is None
    assert session.label([req(1), req(2)]) == [True, True] and session.remaining == 0
    assert session.label([req(2), req(1)]) == [True, True]  # stored labels need no budget


def test_try_label_buys_exactly_what_remains_in_order(store):
    expert = CountingOracle()
    session = LabelingSession(expert, store, budget=3)
    session.label([req(0)])
    got = session.try_label([req(0), req(1), req(2), req(1), req(3), req(4)])
    assert got == [True, True, True, True, None, None]
    assert expert.asked == 3 and session.spent == 3 and session.remaining == 0
    assert session.try_label([req(5), req(2)]) == [None, True]


def test_spent_survives_reopening_the_store(tmp_path):
    path = tmp_path / "labels.db"
    with LabelStore.open(path) as store:
        LabelingSession(OracleExpert(), store, budget=5).label([req(i) for i in range(3)])
    with LabelStore.open(path) as store:
        session = LabelingSession(OracleExpert(), store, budget=5)
        assert session.spent == 3 and session.remaining == 2
        assert LabelingSession(OracleExpert(name="vlm"), store, budget=5).spent == 0  # per expert
        assert LabelingSession(OracleExpert(), store, budget=2).remaining == 0  # never negative


def test_labelling_every_visit_trims_the_last_batch_and_spends_exactly_the_budget(store):
    """Label every query of every step, trimming the last batch to fit: exactly ``budget`` bought."""
    env = make_env("numberline", image_size=32)
    session = LabelingSession(OracleExpert(), store, budget=25)
    episode = 0
    obs, _ = env.reset(seed=0)
    while session.remaining:
        batch = [LabelRequest.from_env(env, obs, q, episode=episode, step=env.step_count) for q in (LESS, GREATER)]
        while session.cost(batch) > session.remaining:
            batch.pop()
        for label, request in zip(session.label(batch), batch):
            assert label == request.oracle()
        obs, _, terminated, truncated, _ = env.step(int(env.answer(LESS)))  # the oracle policy
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset(seed=episode)
    assert store.count("oracle") == 25 == session.spent
    images, queries, labels = store.dataset("oracle")
    assert images.shape[0] == 25 and set(queries) <= {LESS, GREATER}


def test_from_env_snapshots_the_oracle_at_request_time(store):
    env = make_env("numberline", image_size=32)
    obs, _ = env.reset(seed=1)
    requests = [LabelRequest.from_env(env, obs, q) for q in (LESS, GREATER)]
    truths = [env.answer(LESS), env.answer(GREATER)]
    for _ in range(3):  # move on before buying: the labels must still describe `obs`
        env.step(0)
    assert LabelingSession(OracleExpert(), store, budget=2).label(requests) == truths
    assert requests[0].context.startswith("Number line")
    unknown = LabelRequest.from_env(env, obs, "Is it raining?")
    with pytest.raises(UnknownQueryError):
        OracleExpert().answer([unknown])


def test_oracle_needs_ground_truth():
    with pytest.raises(ValueError, match="needs ground truth"):
        OracleExpert().answer([LabelRequest(np.zeros((4, 4, 3), np.uint8), "q")])


def test_oracle_noise_rate_and_reproducibility():
    requests = [req(i % 256, f"q{i}", truth=bool(i % 2)) for i in range(4000)]

    def flips(expert):
        answers = expert.answer(requests[:1000]) + expert.answer(requests[1000:])  # batching is irrelevant
        return np.array([a.label != r.oracle() for a, r in zip(answers, requests)])

    first = flips(OracleExpert(noise=0.2, seed=7))
    assert abs(first.mean() - 0.2) < 0.03  # binomial sd ~0.006: a 5-sigma band
    assert np.array_equal(first, flips(OracleExpert(noise=0.2, seed=7)))
    assert not np.array_equal(first, flips(OracleExpert(noise=0.2, seed=8)))
    assert not flips(OracleExpert(seed=7)).any()
    assert OracleExpert(noise=1.0).answer([req(0)])[0] == ExpertAnswer(False, "noise-flipped")


def test_bad_arguments_and_a_misbehaving_expert(store):
    with pytest.raises(ValueError):
        OracleExpert(noise=1.5)
    with pytest.raises(ValueError):
        LabelingSession(OracleExpert(), store, budget=-1)
    with pytest.raises(CerlError, match="uint8 HxWx3"):
        LabelRequest(np.zeros((4, 4)), "q")
    with pytest.raises(CerlError, match="non-empty query"):
        LabelRequest(np.zeros((4, 4, 3), np.uint8), "")

    class Short:
        name = "short"

        def answer(self, requests):
            return []

    with pytest.raises(CerlError, match="gave 0 answers to 1 requests"):
        LabelingSession(Short(), store, budget=5).label([req(1)])
    assert store.count() == 0
