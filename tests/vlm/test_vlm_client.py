"""The OpenAI-compatible client against a local server: the exchange, re-asks, retries, timeouts,
concurrency, usage and cost. All traffic to 127.0.0.1."""

import threading
import time
from datetime import datetime, timedelta, timezone

import numpy as np
import pytest

from cerl_deploy.tasks import make_env
from cerl_deploy.experts.vlm.client import (
    REPAIR_MESSAGE,
    ServerUnavailable,
    UnreadableAnswers,
    VLMConfig,
    parse_retry_after,
)
from cerl_deploy.experts.vlm.prompts import build_prompt
from cerl_deploy.tasks import get_task
from tests.helpers.vlm_fixtures import make_client, server  # noqa: F401  (fixtures)

SECRET = "sk-test-9f8e7d6c5b4a"


@pytest.fixture
def frozenlake():
    env = make_env("frozenlake-4x4", image_size=32)
    obs, info = env.reset(seed=5)
    return env, obs, info["text"]


def prompt_for(env, query, context):
    return build_prompt(get_task("frozenlake-4x4").prompt_template(), query, context)


def test_a_correct_exchange_carries_the_prompt_and_the_image(server, make_client, frozenlake, monkeypatch):
    env, obs, context = frozenlake
    monkeypatch.setenv("CERL_TEST_KEY", SECRET)
    client = make_client(api_key_env="CERL_TEST_KEY", price_input=0.4, price_output=1.6, max_tokens=300)
    for query in env.ORACLE:  # the server answers with the oracle's verdict, read from the prompt
        answer = client.ask(prompt_for(env, query, context), obs)
        assert answer.label == env.answer(query) and answer.attempts == 1
        assert answer.raw.startswith('{"id": "chatcmpl-fake-') and '"usage"' in answer.raw
    assert len(server.exchanges) == len(env.ORACLE)
    first = server.exchanges[0]
    assert first.headers["Authorization"] == f"Bearer {SECRET}"
    assert first.body["model"] == "oracle-echo" and first.body["max_tokens"] == 300 and first.body["temperature"] == 0
    content = first.body["messages"][0]["content"]
    assert first.body["messages"][0]["role"] == "user" and [p["type"] for p in content] == ["text", "image_url"]
    assert content[1]["image_url"]["url"].startswith("data:image/png;base64,")
    assert np.array_equal(first.image, obs)  # PNG is lossless: the server sees the model's frame
    assert first.prompt == prompt_for(env, next(iter(env.ORACLE)), context)
    usage = client.usage
    assert usage.answers == 8 and usage.http_requests == 8 and usage.failures == 0
    assert usage.prompt_tokens > 0 and usage.completion_tokens > 0
    assert usage.cost_usd == pytest.approx((usage.prompt_tokens * 0.4 + usage.completion_tokens * 1.6) / 1e6)
    assert SECRET not in repr(client) and SECRET not in str(client.config.to_dict())


def test_a_refused_key_fails_at_once_without_showing_it(server, make_client, frozenlake, monkeypatch):
    env, obs, context = frozenlake
    monkeypatch.setenv("CERL_TEST_KEY", SECRET)
    server.faults.extend(["401"])
    with pytest.raises(ServerUnavailable, match=r"HTTP 401.*check the API key in \$CERL_TEST_KEY") as exc:
        make_client(api_key_env="CERL_TEST_KEY").ask(prompt_for(env, next(iter(env.ORACLE)), context), obs)
    assert SECRET not in str(exc.value) and len(server.exchanges) == 1
    server.faults.extend(["400"])
    with pytest.raises(ServerUnavailable, match="refused the request: HTTP 400: scripted HTTP 400"):
        make_client().ask("q", obs)
    assert len(server.exchanges) == 2  # 4xx other than 408/429 is not retried


def test_malformed_answers_are_asked_again_then_recorded_as_failures(server, make_client, frozenlake):
    env, obs, context = frozenlake
    query = "Does moving RIGHT lead to a non-hole tile?"
    client = make_client(parse_attempts=3)
    server.faults.extend(["malformed", "bad-verdict"])
    answer = client.ask(prompt_for(env, query, context), obs)
    assert answer.label == env.answer(query) and answer.attempts == 3
    repair = server.exchanges[2].body["messages"]
    assert [m["role"] for m in repair] == ["user", "assistant", "user"]
    assert repair[1]["content"] == '{"thought": "hard to say", "action": "Maybe"}'
    assert repair[2]["content"] == REPAIR_MESSAGE.format(reason='"action" must be "True" or "False", got "Maybe"')
    assert client.usage.reasks == 2 and client.usage.answers == 1

    server.faults.extend(["malformed"] * 3)
    with pytest.raises(UnreadableAnswers, match="gave 3 answers to one question and none could be read"):
        client.ask(prompt_for(env, query, context), obs)
    assert client.usage.failures == 1 and client.usage.reasks == 4
    assert client.usage.prompt_tokens == sum(len(e.prompt) // 4 + 85 + 7 for e in server.exchanges)  # re-asks cost


def test_429_waits_as_long_as_retry_after_says(server, make_client, frozenlake):
    env, obs, context = frozenlake
    server.faults.extend(["429:0.4"])
    client = make_client(backoff_s=0.001)
    client.ask(prompt_for(env, next(iter(env.ORACLE)), context), obs)
    first, second = server.exchanges
    assert first.status == 429 and second.status == 200
    assert second.started - first.ended >= 0.4  # honoured, although the backoff would be ~1 ms
    assert client.usage.http_retries == 1


def test_retry_after_as_seconds_http_date_or_milliseconds():
    now = datetime(2025, 1, 1, 12, 0, 0, tzinfo=timezone.utc)
    later = (now + timedelta(seconds=7)).strftime("%a, %d %b %Y %H:%M:%S GMT")
    assert parse_retry_after({"Retry-After": "3"}, now) == 3.0
    assert parse_retry_after({"Retry-After": "1.5"}, now) == 1.5
    assert parse_retry_after({"Retry-After": later}, now) == 7.0
    assert parse_retry_after({"Retry-After": "Wed, 01 Jan 2020 00:00:00 GMT"}, now) == 0.0  # past: now
    assert parse_retry_after({"retry-after-ms": "250", "Retry-After": "9"}, now) == 0.25
    assert parse_retry_after({"Retry-After": "soon"}, now) is None and parse_retry_after({}, now) is None


def test_5xx_are_retried_with_growing_backoff_and_a_bound(server, make_client, frozenlake):
    env, obs, context = frozenlake
    server.faults.extend(["500", "503", "not-json"])
    client = make_client(backoff_s=0.05, backoff_max_s=1.0)
    client.ask(prompt_for(env, next(iter(env.ORACLE)), context), obs)
    ex = server.exchanges
    assert [e.status for e in ex] == [500, 503, 200, 200]
    gaps = [b.started - a.ended for a, b in zip(ex, ex[1:])]
    assert gaps[0] >= 0.025 and gaps[1] >= 0.05 and gaps[2] >= 0.1  # uniform in [d/2, d], d = 0.05 * 2^k
    assert client.usage.http_retries == 3 and client.usage.answers == 1

    server.default_fault = "500"
    with pytest.raises(ServerUnavailable, match="not answering: 4 attempts failed, the last with HTTP 500"):
        client.ask("any", obs)
    assert len(server.exchanges) == 4 + 4  # bounded: max_attempts requests, then a clear failure


def test_a_hanging_server_times_out_and_a_dropped_connection_is_retried(server, make_client, frozenlake):
    env, obs, context = frozenlake
    client = make_client(timeout_s=1.0)  # room for the good third answer on a loaded machine
    server.faults.extend(["hang", "drop"])
    t0 = time.monotonic()
    answer = client.ask(prompt_for(env, next(iter(env.ORACLE)), context), obs)
    assert answer.label == env.answer(next(iter(env.ORACLE)))
    assert 1.0 <= time.monotonic() - t0 < 5
    assert len(server.exchanges) == 3 and client.usage.http_retries == 2

    server.default_fault = "hang"
    with pytest.raises(ServerUnavailable, match=r"4 attempts failed, the last with no response within 1 s"):
        client.ask("any", obs)


def test_a_slow_server_gets_concurrent_requests_up_to_the_limit(server, make_client, frozenlake):
    env, obs, context = frozenlake
    server.delay_s = 0.25
    client = make_client(concurrency=3)
    queries = list(env.ORACLE)[:4] * 2 + [next(iter(env.ORACLE))]  # 9 questions
    items = [(prompt_for(env, q, context), obs) for q in queries]
    t0 = time.monotonic()
    got = dict(client.ask_many(items))
    elapsed = time.monotonic() - t0
    assert sorted(got) == list(range(9)) and all(got[i].label == env.answer(q) for i, q in enumerate(queries))
    assert server.max_in_flight == 3  # overlapped, and never more than the limit
    assert elapsed < 9 * 0.25 * 0.7  # 3 waves of 0.25 s, not 9 in a row (generous on a busy machine)

    server.max_in_flight = 0  # two threads share one client: the limit is per client
    threads = [threading.Thread(target=lambda: list(client.ask_many(items[:4]))) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert server.max_in_flight == 3


def test_a_failing_batch_yields_what_was_answered_then_raises(server, make_client, frozenlake):
    env, obs, context = frozenlake
    client = make_client(concurrency=2, max_attempts=2)
    server.faults.extend([None, None, None])  # three answers, then the server is down
    server.default_fault = "503"
    items = [(prompt_for(env, q, context), obs) for q in env.ORACLE]
    got = []
    with pytest.raises(ServerUnavailable, match="not answering"):
        for index, answer in client.ask_many(items):
            got.append(index)
    assert len(got) == 3 == len(server.answered)
    # no question is started once one has failed: at most the 2 in flight then, besides the answered
    started = {e.prompt for e in server.exchanges}
    assert len(started) <= 3 + 2 < len(items)


def test_config_checks():
    with pytest.raises(Exception, match="http:// or https://"):
        VLMConfig("127.0.0.1:8000/v1", "m")
    with pytest.raises(Exception, match="concurrency must be at least 1"):
        VLMConfig("http://127.0.0.1:1/v1", "m", concurrency=0)
    assert VLMConfig("http://h/v1/", "m").endpoint == "http://h/v1/chat/completions"
