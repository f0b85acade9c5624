"""An OpenAI-compatible Chat Completions client for the expert: one request per (image, query).

Works against the OpenAI API and local OpenAI-compatible servers (vLLM, Ollama, llama.cpp's
server): ``POST {base_url}/chat/completions`` with one user message holding the prompt text and
the frame as a PNG data URL. The API key is read from an environment variable
(``VLMConfig.api_key_env``) when the client is made; it goes into the ``Authorization`` header
only, is never part of a config, a repr, a log line or an error message.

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
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import asdict, dataclass, fields
from datetime import datetime, timezone
from typing import Iterable, Iterator, Sequence

from cerl_deploy.extras import require

require("vlm", "the VLM expert")

import httpx  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from cerl_deploy.errors import CerlError, ExpertUnavailable  # noqa: E402
from cerl_deploy.experts.vlm.config import VLMConfig  # noqa: E402,F401  (the client's settings)
from cerl_deploy.experts.vlm.parse import UnparseableAnswer, parse_verdict  # noqa: E402

RETRYABLE_STATUS = frozenset({408, 425, 429})
"""Besides every 5xx."""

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
        other = other.to_dict() if isinstance(other, VLMUsage) else dict(other or {})
        return VLMUsage(**{f.name: getattr(self, f.name) + type(getattr(self, f.name))(other.get(f.name, 0))
                           for f in fields(self)})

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
    """``choices[0].message.content`` as text (content parts are joined), None if missing."""
    try:
        content = data["choices"][0]["message"]["content"]  # type: ignore[index]
    except (KeyError, IndexError, TypeError):
        return None
    if isinstance(content, list):
        content = "".join(p.get("text", "") for p in content if isinstance(p, dict))
    return content if isinstance(content, str) else None


def _tokens(data: dict) -> tuple[int, int]:
    usage = data.get("usage") if isinstance(data, dict) else None
    if not isinstance(usage, dict):
        return 0, 0

    def count(key: str) -> int:
        value = usage.get(key)
        return int(value) if isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0 else 0

    return count("prompt_tokens"), count("completion_tokens")


class VLMClient:
    """Asks a VLM about (prompt, image) pairs. Thread-safe; use as a context manager or :meth:`close`."""

    def __init__(self, config: VLMConfig, *, transport: httpx.BaseTransport | None = None, seed: int | None = None):
        self.config = config
        key = os.environ.get(config.api_key_env, "").strip() if config.api_key_env else ""
        self._secret = key
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        self._http = httpx.Client(
            headers=headers, transport=transport, timeout=httpx.Timeout(config.timeout_s),
            limits=httpx.Limits(max_connections=config.concurrency, max_keepalive_connections=config.concurrency),
        )
        self._slots = threading.BoundedSemaphore(config.concurrency)
        self._lock = threading.Lock()
        self._rng = random.Random(seed)
        self.usage = VLMUsage()

    @property
    def has_api_key(self) -> bool:
        return bool(self._secret)

    def __repr__(self) -> str:
        return f"VLMClient({self.config.base_url!r}, model={self.config.model!r})"

    def close(self) -> None:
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
            return VLMAnswer(verdict.label, verdict.thought, text, total_in, total_out, attempt)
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
            if attempt > 1:
                self._add(http_retries=1)
            retry_after = None
            try:
                with self._slots:
                    self._add(http_requests=1)
                    response = self._http.post(cfg.endpoint, json=body)
            except httpx.TimeoutException:
                reason = f"no response within {cfg.timeout_s:g} s"
            except httpx.TransportError as exc:
                reason = f"connection failed ({type(exc).__name__})"
            else:
                status = response.status_code
                if status == 200:
                    try:
                        data = response.json()
                    except (json.JSONDecodeError, UnicodeDecodeError):
                        data = None
                    if isinstance(data, dict):
                        return response.text, data
                    reason = "HTTP 200 with a body that is not a JSON object"
                elif status in RETRYABLE_STATUS or status >= 500:
                    reason = f"HTTP {status}{self._detail(response)}"
                    retry_after = parse_retry_after(response.headers)
                else:
                    self._add(failures=1)
                    hint = ""
                    if status in (401, 403):
                        hint = (f" (check the API key in ${cfg.api_key_env})" if self._secret
                                else f" (${cfg.api_key_env} is not set)")
                    raise ServerUnavailable(f"{cfg.endpoint} refused the request: HTTP {status}"
                                            f"{self._detail(response)}{hint}")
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
            else:
                time.sleep(delay)
        self._add(failures=1)
        raise ServerUnavailable(f"the VLM server at {cfg.base_url} is not answering: {cfg.max_attempts} attempts "
                                f"failed, the last with {reason}")

    def _detail(self, response: httpx.Response) -> str:
        try:
            data = response.json()
            message = data["error"]["message"] if isinstance(data.get("error"), dict) else data.get("error")
        except Exception:  # noqa: BLE001 - any body shape: fall back to its text
            message = response.text
        message = " ".join(str(message or "").split())[:200]
        return f": {self._redact(message)}" if message else ""

    def _redact(self, text: str) -> str:
        return text.replace(self._secret, "***") if self._secret else text

    def _uniform(self, low: float, high: float) -> float:
        with self._lock:
            return self._rng.uniform(low, high)

    def _add(self, **counts) -> None:
        with self._lock:
            for name, value in counts.items():
                setattr(self.usage, name, getattr(self.usage, name) + value)


class _Cancelled(ServerUnavailable):
    """A question stopped because its batch is failing (never the failure reported)."""


def answer_all(client: VLMClient, items: Sequence[tuple[str, np.ndarray]]) -> list[VLMAnswer]:
    """Every answer in order, or the first failure."""
    out: list[VLMAnswer | None] = [None] * len(items)
    for i, answer in client.ask_many(items):
        out[i] = answer
    return out  # type: ignore[return-value]
