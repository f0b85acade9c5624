"""The VLM expert behind the labelling session: exact budget under concurrency, free cache hits,
answers kept when the server fails mid-batch, the previous reasoning in the prompt."""

import json

import numpy as np
import pytest

from cerl_deploy.tasks import make_env
from cerl_deploy.errors import ExpertUnavailable
from cerl_deploy.experts.base import Expert, ExpertAnswer, LabelRequest, StreamingExpert
from cerl_deploy.tasks import get_task
from training.experts import BudgetExhausted, LabelingSession
from training.label_store import LabelStore
from cerl_deploy.experts.vlm.expert import VLMExpert
from tests.helpers.vlm_fixtures import make_client, server  # noqa: F401  (fixtures)


@pytest.fixture
def store(tmp_path):
    with LabelStore.open(tmp_path / "labels.sqlite") as s:
        yield s


def frozenlake_requests(n_states=3, seed=0):
    """All eight queries for ``n_states`` FrozenLake states of one episode (oracle-driven moves)."""
    env = make_env("frozenlake-4x4", image_size=16)
    obs, _ = env.reset(seed=seed)
    requests = []
    for step in range(n_states):
        requests += [LabelRequest.from_env(env, obs, q, episode=0, step=step) for q in env.ORACLE]
        move = next(i for i, a in enumerate(env.action_names) if env.answer(f"Does moving {a} lead to a non-hole tile?")
                    and env.landing(i) != env.position)
        obs, *_ = env.step(move)
    return requests


def test_the_expert_satisfies_the_protocols(make_client):
    expert = VLMExpert(make_client(), get_task("frozenlake-4x4").prompt_template())
    assert isinstance(expert, Expert) and isinstance(expert, StreamingExpert) and expert.name == "vlm:oracle-echo"


def test_budget_is_never_exceeded_with_concurrent_requests(server, make_client, store):
    server.delay_s = 0.05
    client = make_client(concurrency=4)
    session = LabelingSession(VLMExpert(client, get_task("frozenlake-4x4").prompt_template()), store, budget=10)
    requests = frozenlake_requests(3)  # 24 distinct pairs
    got = session.try_label(requests)
    assert sum(g is not None for g in got) == 10 and got[10:] == [None] * 14
    assert [g for g in got[:10]] == [r.oracle() for r in requests[:10]]
    assert len(server.exchanges) == 10 and store.count() == 10 and session.remaining == 0
    assert server.max_in_flight > 1  # they did overlap
    with pytest.raises(BudgetExhausted):
        session.label(requests)
    assert len(server.exchanges) == 10  # nothing asked


def test_cache_hits_cost_nothing(server, make_client, store):
    requests = frozenlake_requests(2)
    client = make_client()
    session = LabelingSession(VLMExpert(client, get_task("frozenlake-4x4").prompt_template()), store, budget=100)
    first = session.label(requests)
    assert len(server.exchanges) == 16 and client.usage.answers == 16
    tokens = client.usage.prompt_tokens
    assert session.label(requests) == first and session.label(requests[::-1]) == first[::-1]
    again = LabelingSession(VLMExpert(make_client(), get_task("frozenlake-4x4").prompt_template()), store, budget=100)  # a new process
    assert again.label(requests) == first
    assert len(server.exchanges) == 16 and client.usage.prompt_tokens == tokens and again.spent == 16
    rows = list(store.iter_rows())
    assert all(json.loads(r.raw)["usage"]["prompt_tokens"] > 0 for r in rows)  # the raw response is stored
    assert rows[0].context == requests[0].context


def test_a_server_dying_mid_batch_keeps_every_answer_bought(server, make_client, store):
    server.faults.extend([None] * 5)  # five answers, then down
    server.default_fault = "500"
    client = make_client(concurrency=3, max_attempts=2)
    session = LabelingSession(VLMExpert(client, get_task("frozenlake-4x4").prompt_template()), store, budget=50)
    requests = frozenlake_requests(2)
    with pytest.raises(ExpertUnavailable, match="not answering"):
        session.label(requests)
    assert store.count() == len(server.answered) == 5 == session.spent  # paid for = stored = counted
    answered = {(LabelStore.image_key(r.image), r.query) for r in store.iter_rows()}
    server.default_fault = None  # back up: only the rest is bought
    assert session.label(requests) == [r.oracle() for r in requests]
    assert len(server.answered) == 16 and store.count() == 16
    later = server.answered[5:]
    assert all((LabelStore.image_key(e.image), _query(e.prompt)) not in answered for e in later)


def test_unreadable_answers_are_not_stored(server, make_client, store):
    server.faults.extend(["malformed"] * 2)
    session = LabelingSession(VLMExpert(make_client(parse_attempts=2), get_task("frozenlake-4x4").prompt_template()), store, budget=5)
    request = frozenlake_requests(1)[0]
    with pytest.raises(ExpertUnavailable, match="none could be read"):
        session.label([request])
    assert store.count() == 0 and session.spent == 0
    assert session.label([request]) == [request.oracle()] and session.spent == 1


def test_plain_answer_returns_partial_answers_on_failure(server, make_client):
    server.faults.extend([None, None])
    server.default_fault = "503"
    expert = VLMExpert(make_client(concurrency=1, max_attempts=1), get_task("frozenlake-4x4").prompt_template())
    with pytest.raises(ExpertUnavailable) as exc:
        expert.answer(frozenlake_requests(1)[:4])
    assert [a is not None for a in exc.value.answers] == [True, True, False, False]


def test_a_plain_expert_failing_mid_batch_keeps_its_answers(store):
    class HalfDown:
        name = "half"

        def answer(self, requests):
            answers = [ExpertAnswer(True, "ok") if i % 2 == 0 else None for i in range(len(requests))]
            raise ExpertUnavailable("down for the odd ones", answers=answers)

    requests = frozenlake_requests(1)
    session = LabelingSession(HalfDown(), store, budget=8)
    with pytest.raises(ExpertUnavailable, match="odd ones"):
        session.label(requests)
    assert store.count() == 4 == session.spent and [r.query for r in store.iter_rows()] == [r.query for r in requests[::2]]


def test_previous_reasoning_follows_the_episode(server, make_client, store):
    thoughts = iter(f"thought number {i}" for i in range(100))
    server.answer = lambda ex: json.dumps({"thought": next(thoughts), "action": "True"})
    env = make_env("numberline", image_size=16)
    obs, _ = env.reset(seed=0)
    expert = VLMExpert(make_client(), get_task("numberline").prompt_template())
    session = LabelingSession(expert, store, budget=10)
    less, greater = env.ORACLE
    session.label([LabelRequest.from_env(env, obs, less, episode=0, step=0)])
    session.label([LabelRequest.from_env(env, obs, greater, episode=0, step=0)])
    obs, *_ = env.step(0)
    session.label([LabelRequest.from_env(env, obs, less, episode=0, step=1)])
    session.label([LabelRequest.from_env(env, obs, less, episode=1, step=0)])  # stored: not asked again
    session.label([LabelRequest.from_env(env, obs, greater, episode=1, step=0)])
    prompts = [e.prompt for e in server.exchanges]
    assert "Previous Reasoning:\nnone\n" in prompts[0]
    assert "Previous Reasoning:\nthought number 0\n" in prompts[1]
    assert "Previous Reasoning:\nthought number 1\n" in prompts[2]
    assert len(prompts) == 4 and "Previous Reasoning:\nnone\n" in prompts[3]  # another episode
    assert all(env.describe().split(".")[0] in p for p in prompts)


def _query(prompt):
    env = make_env("frozenlake-4x4", image_size=8)
    return max((q for q in env.ORACLE if f"'{q}'" in prompt), key=len)


def test_images_of_requests_reach_the_server_unchanged(server, make_client, store):
    requests = frozenlake_requests(1)[:2]
    LabelingSession(VLMExpert(make_client(), get_task("frozenlake-4x4").prompt_template()), store, budget=5).label(requests)
    assert all(np.array_equal(e.image, requests[0].image) for e in server.exchanges)


@pytest.mark.parametrize("fault", ["deep", "bigint", "inf-usage", "number-parts", "huge", "drip:0.5"])
def test_a_hostile_answer_mid_batch_keeps_the_labels_bought_with_it(server, make_client, store, fault):
    server.faults.extend([None] * 5 + [fault])  # five good answers, then hostile for good
    server.default_fault = fault
    # With one attempt a good answer slower than the deadline is a failure too, so the deadline
    # leaves a loaded CI machine room (0.5 s once cut a good answer); the drip still outlasts it.
    client = make_client(concurrency=1, max_attempts=1, parse_attempts=1, timeout_s=3.0, max_response_bytes=1 << 20)
    session = LabelingSession(VLMExpert(client, get_task("frozenlake-4x4").prompt_template()), store, budget=50)
    requests = frozenlake_requests(1)
    with pytest.raises(ExpertUnavailable) as exc:
        session.label(requests)
    assert "\n" not in str(exc.value) and client.usage.failures == 1
    assert fault.startswith("drip") or "no response within" not in str(exc.value), exc.value
    assert store.count() == 5 == session.spent  # the five bought before it are kept
    assert [r.label for r in store.iter_rows()] == [r.oracle() for r in requests[:5]]


def test_an_echoed_key_never_reaches_the_label_store(server, make_client, store, monkeypatch, tmp_path):
    secret = "sk-echoed-into-sqlite-42"
    monkeypatch.setenv("CERL_TEST_KEY", secret)
    server.default_fault = lambda: "echo-auth-escaped" if len(server.exchanges) % 2 else "echo-auth"
    session = LabelingSession(VLMExpert(make_client(api_key_env="CERL_TEST_KEY"), "frozenlake-4x4"), store, 4)
    session.label(frozenlake_requests(1)[:4])
    assert all(secret in e.headers["Authorization"] for e in server.exchanges)
    store.close()
    for path in tmp_path.glob("labels.sqlite*"):  # the database and its WAL
        data = path.read_bytes()
        assert secret.encode() not in data and secret.encode("utf-16-le") not in data, path
