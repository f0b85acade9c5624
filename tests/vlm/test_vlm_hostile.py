"""The client against hostile servers (all on 127.0.0.1, each bounded in time): a total deadline per
request, a cap on the body, well-formed but hostile JSON, a key echoed back, a key that cannot be
sent, and requests counted before they are sent."""

import json
import threading
import time
import tracemalloc

import numpy as np
import pytest

from cerl_deploy.errors import CerlError
from cerl_deploy.experts.vlm.client import ServerUnavailable, UnreadableAnswers, VLMClient, VLMConfig
from cerl_deploy.experts.vlm.parse import UnparseableAnswer, parse_verdict
from tests.helpers.vlm_fixtures import make_client, server  # noqa: F401  (fixtures)

SECRET = "sk-hostile-echo-0123456789"
IMAGE = np.zeros((8, 8, 3), np.uint8)


@pytest.fixture(autouse=True)
def says_true(server):
    server.answer = lambda exchange: True  # the prompts here are not a task's: answer True


def one_line(exc: BaseException) -> str:
    text = str(exc)
    assert "\n" not in text and text.isprintable(), text
    return text


@pytest.mark.parametrize("fault", ["drip:0.05", "drip-headers:0.05"])
def test_a_dripping_server_ends_at_the_total_deadline(server, make_client, fault):
    server.faults.append(fault)
    client = make_client(timeout_s=0.8, max_attempts=1)
    t0 = time.monotonic()
    with pytest.raises(ServerUnavailable, match="1 attempts failed, the last with no response within 0.8 s") as exc:
        client.ask("q", IMAGE)
    elapsed = time.monotonic() - t0
    assert 0.7 < elapsed < 1.5, elapsed  # every byte came 0.05 s after the last: only a total deadline stops it
    one_line(exc.value)
    assert client.usage.failures == 1 and client.usage.http_requests == 1


def test_the_deadline_still_lets_a_slow_complete_answer_through(server, make_client):
    server.faults.append("slow:0.3")
    answer = make_client(timeout_s=1.5, max_attempts=1).ask("q", IMAGE)
    assert answer.label is True


@pytest.mark.parametrize("fault", ["huge", "huge-chunked"])
def test_a_huge_body_is_refused_at_the_cap_without_buffering_it(server, make_client, fault):
    server.faults.append(fault)
    client = make_client(max_response_bytes=1 << 20, max_attempts=1, timeout_s=5.0)
    tracemalloc.start()
    t0 = time.monotonic()
    try:
        with pytest.raises(ServerUnavailable, match=r"a response body larger than 1,048,576 bytes") as exc:
            client.ask("q", IMAGE)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert time.monotonic() - t0 < 3
    assert peak < 8 << 20, peak  # a few MiB at most, not the 3 GiB the server offers
    one_line(exc.value)


@pytest.mark.parametrize("fault, reason", [
    ("deep", "nested too deeply"),
    ("bigint", "an integer of"),
    ("inf-usage", "Infinity is not JSON"),
])
def test_hostile_json_bodies_are_recorded_failures_of_one_line(server, make_client, fault, reason):
    server.default_fault = fault
    client = make_client(max_attempts=2)
    with pytest.raises(ServerUnavailable, match="body that is not a JSON object") as exc:
        client.ask("q", IMAGE)
    assert reason in one_line(exc.value)
    assert client.usage.failures == 1 and client.usage.answers == 0 and len(server.exchanges) == 2


def test_token_counts_that_are_no_counts_are_refused(server, make_client):
    huge = {"id": "x", "choices": [{"message": {"content": '{"action": "True"}'}}],
            "usage": {"prompt_tokens": 10**40, "completion_tokens": 1}}
    server.faults.append("bigint")  # 5,000 digits: above the JSON limit
    with pytest.raises(ServerUnavailable):
        make_client(max_attempts=1).ask("q", IMAGE)
    # 40 digits parse, but are no token count (the cost would overflow a float at 10**309)
    from cerl_deploy.experts.vlm.client import _tokens, _UnusableResponse
    with pytest.raises(_UnusableResponse, match="usage.prompt_tokens is not a token count"):
        _tokens(huge)
    assert _tokens({"usage": {"prompt_tokens": 12.0, "completion_tokens": None}}) == (12, 0)


@pytest.mark.parametrize("fault", ["number-parts", "deep-content"])
def test_hostile_content_is_asked_again_then_a_failure_of_one_line(server, make_client, fault):
    server.default_fault = fault
    client = make_client(parse_attempts=2)
    with pytest.raises(UnreadableAnswers, match="none could be read") as exc:
        client.ask("q", IMAGE)
    one_line(exc.value)
    assert client.usage.failures == 1 and client.usage.reasks == 1


@pytest.mark.parametrize("text", [
    "{" * 60_000,
    '{"a": ' * 10_000,
    '{"action": "True", "why": ' + "[" * 50_000 + "]" * 50_000 + "}",
    '{"x' * 20_000,
    '{"action": "True", "n": ' + "1" * 5000 + "}",
    '{"action": "True", "n": NaN}',
    '{"action": "True", "x": 1e999}',
    '{"action": ' + "[" * 40 + "]" * 40 + "}",
    "x" * (100 << 10),
])
def test_parse_verdict_rejects_hostile_text_with_its_own_error(text):
    t0 = time.monotonic()
    with pytest.raises(UnparseableAnswer):
        parse_verdict(text)
    assert time.monotonic() - t0 < 2


def test_a_hostile_object_does_not_hide_a_good_verdict():
    assert parse_verdict('{"n": 1e999} then {"thought": "ok", "action": "False"}').label is False
    assert parse_verdict("{{{{ " + '{"action": "True"}').label is True  # junk before an object is skipped


@pytest.mark.parametrize("fault", ["echo-auth", "echo-auth-escaped"])
def test_an_echoed_api_key_is_redacted_from_the_stored_answer(server, make_client, monkeypatch, fault):
    monkeypatch.setenv("CERL_TEST_KEY", SECRET)
    server.faults.append(fault)
    answer = make_client(api_key_env="CERL_TEST_KEY").ask("q", IMAGE)
    assert server.exchanges[0].headers["Authorization"] == f"Bearer {SECRET}"  # the key was sent
    assert SECRET in json.loads(json.dumps(server.exchanges[0].content)) or fault == "echo-auth"
    assert answer.label is True
    assert SECRET not in answer.raw and SECRET not in answer.thought
    assert SECRET not in json.dumps(json.loads(answer.raw))  # not behind JSON escapes either
    assert "***" in json.loads(answer.raw)["echo"]["authorization"]


def test_an_echoed_key_in_an_error_is_redacted(server, make_client, monkeypatch):
    monkeypatch.setenv("CERL_TEST_KEY", SECRET)

    def echo(exchange):
        server.faults.append("400")
        return None

    server.faults.append("401")
    with pytest.raises(ServerUnavailable) as exc:
        make_client(api_key_env="CERL_TEST_KEY").ask("q", IMAGE)
    assert SECRET not in str(exc.value)


@pytest.mark.parametrize("key", ["sk-caf\u00e9-123", "sk-\u2603", "sk-a\nb", "sk-\x1b[2J"])
def test_a_key_that_is_not_printable_ascii_is_a_one_line_error(server, monkeypatch, key):
    monkeypatch.setenv("CERL_TEST_KEY", key)
    with pytest.raises(CerlError, match=r"\$CERL_TEST_KEY: the API key holds the character U\+") as exc:
        VLMClient(VLMConfig(server.url, "oracle-echo", api_key_env="CERL_TEST_KEY"))
    assert key.strip() not in one_line(exc.value)


def test_a_request_is_counted_before_it_is_sent(server, make_client):
    client = make_client(concurrency=3)
    counted_when_sent = []
    server.on_request = lambda exchange: counted_when_sent.append((exchange.index, client.usage.http_requests))
    saved = []
    client.on_request = lambda: saved.append(client.usage.http_requests)
    server.faults.extend(["500", None, None])
    list(client.ask_many([("q", IMAGE)] * 3))
    assert sorted(saved) == [1, 2, 3, 4]  # once per HTTP request, retries included
    assert all(count >= index + 1 for index, count in counted_when_sent)


def test_hostile_servers_never_hang_a_batch(server, make_client):
    """A batch where every fault above appears ends within the deadlines, with one failure."""
    faults = ["drip:0.05", "huge", "deep", "bigint", "inf-usage", "number-parts", "echo-auth"]
    server.default_fault = lambda: faults[threading.get_ident() % len(faults)]
    client = make_client(timeout_s=0.5, max_attempts=2, parse_attempts=2, concurrency=4,
                         max_response_bytes=1 << 20)
    t0 = time.monotonic()
    try:
        list(client.ask_many([("q", IMAGE)] * 8))
    except (ServerUnavailable, UnreadableAnswers) as exc:
        one_line(exc)
    assert time.monotonic() - t0 < 10


def test_closing_the_client_ends_requests_in_flight_at_once(server, make_client):
    """What lets cerl-train stop on SIGTERM in seconds while a server hangs: close() shuts the
    connections down (closing a socket does not wake a thread blocked reading it)."""
    server.default_fault = "hang"
    client = make_client(timeout_s=8.0, max_attempts=3)
    ended = []

    def ask():
        try:
            client.ask("q", IMAGE)
        except ServerUnavailable as exc:
            ended.append((time.monotonic(), str(exc)))

    worker = threading.Thread(target=ask)
    worker.start()
    assert _wait(lambda: server.in_flight == 1)
    t0 = time.monotonic()
    client.close()
    worker.join(10)
    assert ended and ended[0][0] - t0 < 1.0, ended  # not the 8 s timeout, and no retry
    assert len(server.exchanges) == 1


def _wait(predicate, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end and not predicate():
        time.sleep(0.01)
    return predicate()
