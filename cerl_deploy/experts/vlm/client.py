"""An OpenAI-compatible Chat Completions client for the expert: one request per (image, query).

Works against the OpenAI API and local OpenAI-compatible servers (vLLM, Ollama, llama.cpp's
server): ``POST {base_url}/chat/completions`` with one user message holding the prompt text and
the frame as a PNG data URL. The API key is read from an environment variable
(``VLMConfig.api_key_env``) when the client is made; it goes into the ``Authorization`` header
only, is never part of a config, a repr, a log line or an error message, and is replaced by
``***`` in every response text the client hands over (:attr:`VLMAnswer.raw` is stored in the
label store: a server that echoes the request's headers must not put the key on disk). A key
that is not printable ASCII (it could not be sent in a header) is a one-line error.

## Hostile servers
- ``timeout_s`` bounds each HTTP request *in all*, from connecting to the last byte of the body:
  every socket read and write is given only the time left to the request's deadline, so a server
  dripping one byte every half second ends at the deadline like one that sends nothing.
- The body is streamed and refused past ``max_response_bytes`` (a ``Content-Length`` above it is
  refused before reading), so no response is buffered whole beyond that cap.
- The JSON is read strictly (:func:`cerl_deploy.safe_json.loads`: no ``NaN``/``Infinity``,
  bounded nesting and integer digits), ``usage`` must hold token counts, and content parts must
  be text. A response that breaks any of this counts as a bad 200 (retried, then a failure with
  one line), never an exception of another type.
- :attr:`VLMClient.on_request` is called after a request is counted and *before* it is sent, so
  a caller can save the count first: requests in flight when the process dies are counted.

## Faults (all bounded, all in this module, so the behaviour is testable)
- Timeouts, dropped connections, HTTP 408/429 and 5xx, and a 200 whose body is not JSON are
  retried, at most ``max_attempts`` HTTP attempts per answer. The wait before a retry is the
  server's ``Retry-After`` (seconds or an HTTP-date; also ``retry-after-ms``) when it sends one,
  capped at ``retry_after_max_s``; otherwise exponential backoff with "equal jitter":
  ``d = min(backoff_max_s, backoff_s * 2**(k-1))``, a wait uniform in ``[d/2, d]``.
- Other 4xx (bad request, bad key, unknown model) are not retried.
- An answer whose verdict cannot be read (:mod:`cerl_deploy.experts.vlm.parse`) is asked again, with the
  bad answer and the reason in the conversation, up to ``parse_attempts`` answers in all.
- When all attempts fail, :class:`ServerUnavailable` or :class:`UnreadableAnswers` (both
  :class:`~cerl_deploy.errors.ExpertUnavailable`) is raised: nothing is guessed.
- ``concurrency`` bounds the HTTP requests in flight from one client, whatever the number of
  threads using it (a semaphore held for the duration of each request, released while waiting
  to retry).

## Money
Every response's ``usage`` (prompt and completion tokens) is added to :attr:`VLMClient.usage`,
with the cost at ``price_input`` / ``price_output`` US$ per million tokens, re-asks included.
Counting labels against a budget is the caller's business (``training.experts.LabelingSession``).
"""

from __future__ import annotations

import base64
import email.utils
import io
import json
import os
import random
import socket
import threading
import weakref
import time
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import asdict, dataclass, fields
from datetime import datetime, timezone
from typing import Callable, Iterable, Iterator, Sequence

from cerl_deploy.extras import require

require("vlm", "the VLM expert")

import httpcore  # noqa: E402
import httpx  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from cerl_deploy import safe_json  # noqa: E402
from cerl_deploy.errors import CerlError, ExpertUnavailable  # noqa: E402
from cerl_deploy.experts.vlm.config import VLMConfig  # noqa: E402,F401  (the client's settings)
from cerl_deploy.experts.vlm.parse import UnparseableAnswer, parse_verdict  # noqa: E402

RETRYABLE_STATUS = frozenset({408, 425, 429})
"""Besides every 5xx."""
RESPONSE_MAX_DEPTH = 64
"""JSON nesting levels of a response body at most (a chat completion has about six)."""
MAX_TOKEN_COUNT = 10**9
"""More tokens than this in one response's ``usage`` is not a count (it would overflow the cost)."""

REPAIR_MESSAGE = ("Your answer could not be read: {reason}. Respond ONLY with one JSON object of the form "
                  '{{"thought": "<step-by-step reasoning>", "action": "True"}} or '
                  '{{"thought": "<step-by-step reasoning>", "action": "False"}}.')


class ServerUnavailable(ExpertUnavailable):
    """The server did not give a usable response within the allowed attempts, or refused the request."""


class UnreadableAnswers(ExpertUnavailable):
    """Every answer the model gave to one question was unparseable."""


@dataclass
class VLMUsage:
    """What talking to the VLM cost so far."""

    answers: int = 0
    """Verdicts read (what a label store would keep)."""
    failures: int = 0
    """Questions given up on (server down, refused, or unreadable after every re-ask)."""
    http_requests: int = 0
    http_retries: int = 0
    reasks: int = 0
    """Extra answers asked for because an answer could not be read."""
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cost_usd: float = 0.0

    def to_dict(self) -> dict:
        data = asdict(self)
        data["cost_usd"] = round(data["cost_usd"], 9)
        return data

    def merged(self, other: dict | "VLMUsage" | None) -> "VLMUsage":
        """This usage plus ``other`` (e.g. the usage recorded by an earlier run of the same folder)."""
        other = other.to_dict() if isinstance(other, VLMUsage) else other
        if other is None:
            other = {}
        if not isinstance(other, dict):
            raise CerlError(f"the recorded VLM usage must be an object of counts, got {type(other).__name__}")
        total = {}
        for f in fields(self):
            value = other.get(f.name, 0)
            kind = (int, float) if f.name == "cost_usd" else int
            if isinstance(value, bool) or not isinstance(value, kind) or not 0 <= value <= 1e15:
                raise CerlError(f"the recorded VLM usage {f.name!r} is not a count: {str(value)[:40]!r}")
            total[f.name] = getattr(self, f.name) + value
        return VLMUsage(**total)

    def summary(self) -> str:
        return (f"{self.answers:,} answers, {self.failures} failed; {self.http_requests:,} HTTP requests "
                f"({self.http_retries} retries, {self.reasks} re-asks); {self.prompt_tokens:,} prompt + "
                f"{self.completion_tokens:,} completion tokens; US${self.cost_usd:.4f}")


@dataclass(frozen=True)
class VLMAnswer:
    label: bool
    thought: str
    raw: str
    """The response body of the accepted answer, verbatim."""
    prompt_tokens: int = 0
    completion_tokens: int = 0
    attempts: int = 1
    """Answers asked for (1 + re-asks)."""


def png_data_url(image: np.ndarray) -> str:
    """``data:image/png;base64,...`` of a uint8 HxWx3 frame."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise CerlError("a VLM question needs a uint8 HxWx3 image")
    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buffer, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode("ascii")


def parse_retry_after(headers: httpx.Headers | dict, now: datetime | None = None) -> float | None:
    """Seconds to wait from ``retry-after-ms``, or ``Retry-After`` (seconds or an HTTP-date); None
    when neither is there or readable."""
    headers = httpx.Headers(headers)
    millis = headers.get("retry-after-ms")
    if millis is not None:
        try:
            return max(0.0, float(millis) / 1000)
        except ValueError:
            pass
    value = headers.get("retry-after")
    if value is None:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError, IndexError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=timezone.utc)
    return max(0.0, (when - (now or datetime.now(timezone.utc))).total_seconds())


def _message_content(data: object) -> str | None:
    """``choices[0].message.content`` as text (text parts are joined), None if missing or not text."""
    try:
        content = data["choices"][0]["message"]["content"]  # type: ignore[index]
    except (KeyError, IndexError, TypeError):
        return None
    if isinstance(content, list):
        texts = [p.get("text", "") for p in content if isinstance(p, dict) and p.get("type", "text") == "text"]
        if not all(isinstance(t, str) for t in texts):
            return None  # a number or an object where a part holds text: no text to read
        content = "".join(texts)
    return content if isinstance(content, str) else None


def _tokens(data: dict) -> tuple[int, int]:
    """(prompt, completion) tokens of ``usage``; a missing count is 0, one that is not a count
    (negative, fractional, a boolean, astronomically large) is an :class:`_UnusableResponse`."""
    usage = data.get("usage") if isinstance(data, dict) else None
    if usage is None:
        return 0, 0
    if not isinstance(usage, dict):
        raise _UnusableResponse("\"usage\" is not an object")

    def count(key: str) -> int:
        value = usage.get(key, 0)
        if value is None:
            return 0
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= MAX_TOKEN_COUNT:
            raise _UnusableResponse(f"usage.{key} is not a token count")
        return value

    return count("prompt_tokens"), count("completion_tokens")


class _UnusableResponse(ValueError):
    """A 200 whose body cannot be used (the reason); handled like a body that is not JSON."""


class _TooLarge(Exception):
    """A response body longer than ``max_response_bytes``."""


# --- the total deadline of a request ---------------------------------------------------------------
# httpx applies its timeouts to each socket operation. A network backend that gives every read,
# write and connect only the time left to the calling thread's deadline bounds the whole request,
# headers included (a synchronous httpx request runs in the thread that sent it).
_DEADLINE = threading.local()


def _time_left(timeout: float | None, error: type[Exception]) -> float | None:
    deadline = getattr(_DEADLINE, "at", None)
    if deadline is None:
        return timeout
    left = deadline - time.monotonic()
    if left <= 0:
        raise error("the request's deadline passed")
    return left if timeout is None else min(timeout, left)


class _DeadlineStream(httpcore.NetworkStream):
    def __init__(self, inner: httpcore.NetworkStream, backend: "_DeadlineBackend | None" = None):
        self._inner = inner
        if backend is not None:
            backend.streams.add(self)

    def shutdown(self) -> None:
        """Wake any thread blocked reading this connection (close() alone does not, on Linux)."""
        sock = self._inner.get_extra_info("socket")
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def read(self, max_bytes: int, timeout: float | None = None) -> bytes:
        return self._inner.read(max_bytes, _time_left(timeout, httpcore.ReadTimeout))

    def write(self, buffer: bytes, timeout: float | None = None) -> None:
        self._inner.write(buffer, _time_left(timeout, httpcore.WriteTimeout))

    def close(self) -> None:
        self._inner.close()

    def start_tls(self, ssl_context, server_hostname=None, timeout=None) -> httpcore.NetworkStream:
        return _DeadlineStream(self._inner.start_tls(ssl_context, server_hostname,
                                                     _time_left(timeout, httpcore.ConnectTimeout)))

    def get_extra_info(self, info: str):
        return self._inner.get_extra_info(info)


class _DeadlineBackend(httpcore.NetworkBackend):
    def __init__(self, inner: httpcore.NetworkBackend):
        self._inner = inner
        self.streams: weakref.WeakSet[_DeadlineStream] = weakref.WeakSet()
        """The connections made, so that :meth:`VLMClient.close` can end requests in flight."""

    def connect_tcp(self, host, port, timeout=None, local_address=None, socket_options=None):
        return _DeadlineStream(self._inner.connect_tcp(host, port, _time_left(timeout, httpcore.ConnectTimeout),
                                                       local_address, socket_options), self)

    def connect_unix_socket(self, path, timeout=None, socket_options=None):
        return _DeadlineStream(self._inner.connect_unix_socket(path, _time_left(timeout, httpcore.ConnectTimeout),
                                                               socket_options), self)

    def shutdown_all(self) -> None:
        for stream in list(self.streams):
            stream.shutdown()

    def sleep(self, seconds: float) -> None:
        self._inner.sleep(seconds)


def _deadline_transport(limits: httpx.Limits) -> tuple[httpx.HTTPTransport, _DeadlineBackend | None]:
    """httpx's own transport, its connection pool given the deadline backend. (The pool's backend
    is not a public setting of httpx 0.2x; if it moves, the body loop still checks the deadline
    between reads, which bounds a dripping body but not dripping headers.)"""
    transport = httpx.HTTPTransport(limits=limits)
    pool = getattr(transport, "_pool", None)
    inner = getattr(pool, "_network_backend", None)
    if not isinstance(inner, httpcore.NetworkBackend):
        return transport, None
    backend = pool._network_backend = _DeadlineBackend(inner)  # type: ignore[union-attr]
    return transport, backend


def _check_api_key(key: str, variable: str) -> None:
    for i, ch in enumerate(key):
        if not (ch.isascii() and ch.isprintable()):
            raise CerlError(f"${variable}: the API key holds the character U+{ord(ch):04X} at position {i}; "
                            "an API key is printable ASCII (it is sent in an HTTP header)")


class VLMClient:
    """Asks a VLM about (prompt, image) pairs. Thread-safe; use as a context manager or :meth:`close`."""

    def __init__(self, config: VLMConfig, *, transport: httpx.BaseTransport | None = None, seed: int | None = None):
        self.config = config
        key = os.environ.get(config.api_key_env, "").strip() if config.api_key_env else ""
        _check_api_key(key, config.api_key_env)
        self._secret = key
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        limits = httpx.Limits(max_connections=config.concurrency, max_keepalive_connections=config.concurrency)
        self._backend: _DeadlineBackend | None = None
        if transport is None:
            transport, self._backend = _deadline_transport(limits)
        self._http = httpx.Client(headers=headers, transport=transport, timeout=httpx.Timeout(config.timeout_s),
                                  limits=limits)
        self._closed = threading.Event()
        self._slots = threading.BoundedSemaphore(config.concurrency)
        self._lock = threading.Lock()
        self._rng = random.Random(seed)
        self.usage = VLMUsage()
        self.on_request: Callable[[], None] | None = None
        """Called after a request is counted in :attr:`usage` and before it is sent (``cerl-train``
        saves the usage there: a request in flight when the process dies is on disk, counted)."""

    @property
    def has_api_key(self) -> bool:
        return bool(self._secret)

    def __repr__(self) -> str:
        return f"VLMClient({self.config.base_url!r}, model={self.config.model!r})"

    def close(self) -> None:
        """Close the client; requests in flight in other threads end now (their connections are
        shut down) and none is retried, so a process stopping on a signal does not wait for them."""
        self._closed.set()
        if self._backend is not None:
            self._backend.shutdown_all()
        self._http.close()

    def __enter__(self) -> "VLMClient":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    # --- one question ---------------------------------------------------------------------------
    def ask(self, prompt: str, image: np.ndarray, *, abort: threading.Event | None = None) -> VLMAnswer:
        """The verdict for one (prompt, image): HTTP retries and re-asks as the module says."""
        cfg = self.config
        first = {"role": "user", "content": [{"type": "text", "text": prompt},
                                             {"type": "image_url", "image_url": {"url": png_data_url(image)}}]}
        messages: list[dict] = [first]
        reason, last = "", None
        total_in = total_out = 0
        for attempt in range(1, cfg.parse_attempts + 1):
            if attempt > 1:
                self._add(reasks=1)
            body = {"model": cfg.model, "messages": messages, "temperature": cfg.temperature,
                    "max_tokens": cfg.max_tokens}
            text, data = self._post(body, abort)
            prompt_tokens, completion_tokens = _tokens(data)
            total_in, total_out = total_in + prompt_tokens, total_out + completion_tokens
            self._add(prompt_tokens=prompt_tokens, completion_tokens=completion_tokens,
                      cost_usd=cfg.cost(prompt_tokens, completion_tokens))
            content = _message_content(data)
            try:
                if content is None:
                    raise UnparseableAnswer("the response has no choices[0].message.content")
                verdict = parse_verdict(content)
            except UnparseableAnswer as exc:
                reason, last = str(exc), content
                if content is not None:  # show the model its answer and what was wrong with it
                    messages = [first, {"role": "assistant", "content": content},
                                {"role": "user", "content": REPAIR_MESSAGE.format(reason=reason)}]
                continue
            self._add(answers=1)
            return VLMAnswer(verdict.label, self._redact(verdict.thought), self._redacted_body(text, data),
                             total_in, total_out, attempt)
        self._add(failures=1)
        excerpt = "" if last is None else f"; the last one began {self._redact(last.strip()[:120])!r}"
        raise UnreadableAnswers(f"{cfg.model} at {cfg.base_url} gave {cfg.parse_attempts} answers to one question "
                                f"and none could be read ({reason}){excerpt}")

    # --- many questions ---------------------------------------------------------------------------
    def ask_many(self, items: Iterable[tuple[str, np.ndarray]]) -> Iterator[tuple[int, VLMAnswer]]:
        """``(index, answer)`` for each ``(prompt, image)``, in completion order, at most
        ``concurrency`` at a time.

        On the first failure no further question is started and no retry begins, the questions in
        flight finish their current request, their answers are still yielded (they were paid for),
        and then the failure is raised.
        """
        items = list(items)
        if not items:
            return
        if len(items) == 1 or self.config.concurrency == 1:
            for i, (prompt, image) in enumerate(items):
                yield i, self.ask(prompt, image)
            return
        abort = threading.Event()
        pool = ThreadPoolExecutor(max_workers=min(self.config.concurrency, len(items)), thread_name_prefix="vlm")

        def ask(prompt: str, image: np.ndarray) -> VLMAnswer:
            try:
                return self.ask(prompt, image, abort=abort)
            except BaseException:
                abort.set()  # here, not in the consumer: a worker must not take up the next question first
                raise

        futures: dict[Future, int] = {pool.submit(ask, p, img): i for i, (p, img) in enumerate(items)}
        failure: BaseException | None = None
        try:
            pending = set(futures)
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in sorted(done, key=futures.__getitem__):
                    if future.cancelled():
                        continue
                    exc = future.exception()
                    if exc is None:
                        yield futures[future], future.result()
                    elif failure is None or (isinstance(failure, _Cancelled) and not isinstance(exc, _Cancelled)):
                        failure = exc
                        abort.set()
                        for other in pending:
                            other.cancel()
            if failure is not None:
                raise failure
        finally:
            abort.set()
            pool.shutdown(wait=False, cancel_futures=True)

    # --- HTTP -------------------------------------------------------------------------------------
    def _post(self, body: dict, abort: threading.Event | None) -> tuple[str, dict]:
        cfg = self.config
        reason = ""
        for attempt in range(1, cfg.max_attempts + 1):
            if abort is not None and abort.is_set():
                raise _Cancelled("not retried: another question of the same batch failed")
            if self._closed.is_set():
                raise _Cancelled("the client was closed")
            if attempt > 1:
                self._add(http_retries=1)
            retry_after = None
            try:
                with self._slots:
                    self._add(http_requests=1)
                    if self.on_request is not None:
                        self.on_request()
                    status, headers, raw = self._exchange(body)
            except httpx.TimeoutException:
                reason = f"no response within {cfg.timeout_s:g} s"
            except httpx.TransportError as exc:
                reason = f"connection failed ({type(exc).__name__})"
            except _TooLarge:
                reason = f"a response body larger than {cfg.max_response_bytes:,} bytes"
            else:
                if status == 200:
                    try:
                        data = safe_json.loads(raw, max_depth=RESPONSE_MAX_DEPTH)
                        if not isinstance(data, dict):
                            raise _UnusableResponse("not a JSON object")
                        _tokens(data)  # refuses a usage that is not token counts
                        return raw.decode("utf-8"), data
                    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                        why = exc.msg if isinstance(exc, json.JSONDecodeError) else "not UTF-8"
                        reason = f"HTTP 200 with a body that is not a JSON object ({why})"
                    except _UnusableResponse as exc:
                        reason = f"HTTP 200 with a body that is not a usable completion ({exc})"
                elif status in RETRYABLE_STATUS or status >= 500:
                    reason = f"HTTP {status}{self._detail(raw)}"
                    retry_after = parse_retry_after(headers)
                else:
                    self._add(failures=1)
                    hint = ""
                    if status in (401, 403):
                        hint = (f" (check the API key in ${cfg.api_key_env})" if self._secret
                                else f" (${cfg.api_key_env} is not set)")
                    raise ServerUnavailable(f"{cfg.endpoint} refused the request: HTTP {status}"
                                            f"{self._detail(raw)}{hint}")
            if attempt == cfg.max_attempts:
                break
            if retry_after is not None:
                delay = min(retry_after, cfg.retry_after_max_s)
                delay += self._uniform(0.0, min(1.0, 0.1 * delay))  # never earlier than asked
            else:
                cap = min(cfg.backoff_max_s, cfg.backoff_s * 2 ** (attempt - 1))
                delay = self._uniform(cap / 2, cap)
            if abort is not None:
                if abort.wait(delay):
                    raise _Cancelled("not retried: another question of the same batch failed")
            elif self._closed.wait(delay):
                raise _Cancelled("the client was closed")
        self._add(failures=1)
        raise ServerUnavailable(f"the VLM server at {cfg.base_url} is not answering: {cfg.max_attempts} attempts "
                                f"failed, the last with {self._redact(reason)}")

    def _exchange(self, body: dict) -> tuple[int, httpx.Headers, bytes]:
        """One HTTP request within the deadline: (status, headers, body of at most the cap)."""
        cfg = self.config
        cap = cfg.max_response_bytes
        deadline = time.monotonic() + cfg.timeout_s
        _DEADLINE.at = deadline
        try:
            with self._http.stream("POST", cfg.endpoint, json=body) as response:
                declared = response.headers.get("content-length", "")
                if declared.strip().isdigit() and int(declared) > cap:
                    raise _TooLarge
                chunks, size = [], 0
                for chunk in response.iter_bytes():
                    size += len(chunk)
                    if size > cap:
                        raise _TooLarge
                    chunks.append(chunk)
                    if time.monotonic() > deadline:  # any transport: the deadline holds between reads too
                        raise httpx.ReadTimeout("the request's deadline passed")
                return response.status_code, response.headers, b"".join(chunks)
        except httpx.DecodingError as exc:  # a body whose Content-Encoding does not decode
            raise httpx.TransportError(str(exc)) from None
        finally:
            _DEADLINE.at = None

    def _detail(self, raw: bytes) -> str:
        """The error message of an error response's body, one line of printable text."""
        text = raw[:64 << 10].decode("utf-8", "replace")
        try:
            data = safe_json.loads(text, max_depth=16)
            error = data.get("error") if isinstance(data, dict) else None
            message = error.get("message") if isinstance(error, dict) else error
            if not isinstance(message, str):
                message = text
        except (json.JSONDecodeError, ValueError):
            message = text
        message = " ".join("".join(c if c.isprintable() else " " for c in message[:1000]).split())[:200]
        return f": {self._redact(message)}" if message else ""

    def _redact(self, text: str) -> str:
        """``text`` with the API key (as is, or JSON-escaped) replaced by ``***``."""
        if not self._secret:
            return text
        for form in (self._secret, json.dumps(self._secret)[1:-1]):
            text = text.replace(form, "***")
        return text

    def _redacted_body(self, text: str, data: dict) -> str:
        """The response body as stored: verbatim with the key redacted, or, when the key hides
        in it behind JSON escapes (``\\u0073k-...``), the parsed body re-serialised with every
        string redacted."""
        text = self._redact(text)
        if not self._secret or not _holds_text(data, self._secret):
            return text
        return json.dumps(_map_strings(data, self._redact), ensure_ascii=False)

    def _uniform(self, low: float, high: float) -> float:
        with self._lock:
            return self._rng.uniform(low, high)

    def _add(self, **counts) -> None:
        with self._lock:
            for name, value in counts.items():
                setattr(self.usage, name, getattr(self.usage, name) + value)


def _holds_text(value: object, needle: str) -> bool:
    """Whether any string (key or value) in a parsed JSON value contains ``needle`` (no recursion)."""
    stack = [value]
    while stack:
        item = stack.pop()
        if isinstance(item, str):
            if needle in item:
                return True
        elif isinstance(item, dict):
            stack.extend(item.keys())
            stack.extend(item.values())
        elif isinstance(item, list):
            stack.extend(item)
    return False


def _map_strings(value: object, fn: Callable[[str], str]) -> object:
    """``value`` with ``fn`` applied to every string (depth is bounded by safe_json.loads)."""
    if isinstance(value, str):
        return fn(value)
    if isinstance(value, dict):
        return {fn(k): _map_strings(v, fn) for k, v in value.items()}
    if isinstance(value, list):
        return [_map_strings(v, fn) for v in value]
    return value


class _Cancelled(ServerUnavailable):
    """A question stopped because its batch is failing (never the failure reported)."""


def answer_all(client: VLMClient, items: Sequence[tuple[str, np.ndarray]]) -> list[VLMAnswer]:
    """Every answer in order, or the first failure."""
    out: list[VLMAnswer | None] = [None] * len(items)
    for i, answer in client.ask_many(items):
        out[i] = answer
    return out  # type: ignore[return-value]
