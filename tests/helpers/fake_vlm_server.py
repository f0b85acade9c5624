"""A local OpenAI-compatible Chat Completions server for tests and demos: no model, scripted faults.

:class:`FakeVLMServer` listens on 127.0.0.1 (an ephemeral port by default) in a background
thread and answers ``POST /v1/chat/completions`` the way an OpenAI-compatible server does
(``choices[0].message.content`` and ``usage``). What it answers:

- by default the *oracle's verdict*, read from the prompt: for the tasks whose text context fixes
  the oracle's answer (NumberLine, FrozenLake 4x4 and 8x8; :func:`prompt_oracle`), the server
  rebuilds the state from the prompt and asks the env's own oracle (model name ``oracle-echo``);
- or whatever ``answer(exchange)`` returns: a bool (a verdict, formatted as JSON in a code
  fence with a short thought), a str (the raw content), or None (fall back to the oracle).

Faults are scripted: strings in :attr:`FakeVLMServer.faults`, consumed one per request (then
:attr:`default_fault`, normally None; it may be a callable drawing a fault per request):

``"429"`` / ``"429:S"`` (Retry-After S seconds) / ``"429-date:S"`` (Retry-After as an HTTP-date),
``"500"``, ``"502"``, ``"503"``, ``"400"``, ``"401"``, ``"hang"`` (no response until ``hang_s`` or
:meth:`close`, then the connection drops), ``"drop"`` (the connection closes without a response),
``"slow:S"`` (answer after S seconds), ``"malformed"`` (prose, no JSON), ``"bad-verdict"``
(``"action": "Maybe"``), ``"not-json"`` (a 200 whose body is HTML).

Hostile servers (each bounded by ``hang_s`` and by the client hanging up):
``"drip:S"`` (a valid answer sent one byte every S seconds), ``"drip-headers:S"`` (the status
line and headers dripped the same way), ``"huge"`` (a 200 declaring a 3 GiB body, then sending
zeros while the client reads), ``"huge-chunked"`` (the same without a length), ``"deep"`` (JSON
nested 100,000 deep), ``"bigint"`` (a 5,000-digit ``usage.prompt_tokens``), ``"inf-usage"``
(``Infinity`` and ``NaN`` in ``usage``), ``"number-parts"`` (content parts whose ``text`` is a
number), ``"deep-content"`` (an answer text nested 100,000 deep), ``"echo-auth"`` (a valid
answer whose content and headers repeat the request's ``Authorization`` header, the way some
debugging proxies do; also ``"echo-auth-escaped"``, with the key behind JSON ``\\u`` escapes).

Every request is recorded as an :class:`Exchange` (the JSON body, prompt text, decoded image,
headers, times, status), and :attr:`max_in_flight` is the most requests it held at once.
"""

from __future__ import annotations

import base64
import email.utils
import io
import json
import re
import socket
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Callable

import numpy as np
from PIL import Image

MODEL = "oracle-echo"


@dataclass
class Exchange:
    """One request the server received."""

    index: int
    body: dict
    prompt: str
    image: np.ndarray | None
    headers: dict[str, str]
    started: float
    ended: float = 0.0
    status: int = 0
    fault: str | None = None
    content: str | None = None

    @property
    def answered(self) -> bool:
        """A 200 with a readable body (what an API bills for)."""
        return self.status == 200 and self.fault not in ("not-json",)


def _decode_image(url: str) -> np.ndarray | None:
    match = re.match(r"data:image/[a-z]+;base64,(.*)", url, re.S)
    if not match:
        return None
    return np.array(Image.open(io.BytesIO(base64.b64decode(match.group(1)))).convert("RGB"))


def split_message(body: dict) -> tuple[str, np.ndarray | None]:
    """The first user message's text and image of a Chat Completions body."""
    for message in body.get("messages", []):
        if message.get("role") != "user":
            continue
        content = message.get("content")
        if isinstance(content, str):
            return content, None
        text = "".join(p.get("text", "") for p in content if p.get("type") == "text")
        image = next((_decode_image(p["image_url"]["url"]) for p in content if p.get("type") == "image_url"), None)
        return text, image
    return "", None


# --- the oracle, read from the prompt ------------------------------------------------------------
_ENV_LOCK = threading.Lock()
_FROZENLAKE_ENVS: dict[int, object] = {}


def _condition(prompt: str, queries) -> str | None:
    """The longest known query that the prompt quotes ('...')."""
    found = [q for q in queries if f"'{q}'" in prompt]
    return max(found, key=len) if found else None


def prompt_oracle(prompt: str) -> bool | None:
    """The oracle's verdict for the state and condition that ``prompt`` describes, or None when the
    prompt's task is not one whose text context fixes the answer (NumberLine, FrozenLake)."""
    from cerl_deploy.tasks.frozenlake.env import RandomFrozenLakeEnv
    from cerl_deploy.tasks.numberline.env import NumberLineEnv

    line = re.search(r"Number line from 0 to (\d+)\. Target: (\d+)\. Current: (\d+)\.", prompt)
    if line:
        query = _condition(prompt, NumberLineEnv.ORACLE)
        if query is None:
            return None
        env = NumberLineEnv.__new__(NumberLineEnv)  # state only: the predicates read two ints
        env.target, env.position = int(line.group(2)), int(line.group(3))
        return bool(NumberLineEnv.ORACLE[query](env))
    size = re.search(r"FrozenLake-v1 on an? (\d+)x\1 grid", prompt)
    agent = re.search(r"Agent is currently at \(row (\d+), column (\d+)\)", prompt)
    if size and agent:
        query = _condition(prompt, RandomFrozenLakeEnv.ORACLE)
        n = int(size.group(1))
        tiles = {(int(r), int(c)): t for r, c, t in re.findall(r"\((\d+),(\d+)\)=([SFHG])", prompt)}
        if query is None or len(tiles) != n * n:
            return None
        desc = ["".join(tiles[r, c] for c in range(n)) for r in range(n)]
        with _ENV_LOCK:
            env = _FROZENLAKE_ENVS.get(n)
            if env is None:
                env = _FROZENLAKE_ENVS[n] = RandomFrozenLakeEnv(size=n, image_size=8)
                env.reset(seed=0)
            if ["".join(t.decode() for t in row) for row in env.lake.desc] != desc:
                env.set_map(desc)
            env.lake.s = int(agent.group(1)) * n + int(agent.group(2))
            return env.answer(query)
    return None


def verdict_content(label: bool, thought: str = "") -> str:
    """How the server phrases a verdict: the JSON answer in a code fence, with a line around it."""
    answer = json.dumps({"thought": thought or f"The condition is {'true' if label else 'false'} here.",
                         "action": "True" if label else "False"}, indent=2)
    return f"Here is my answer.\n```json\n{answer}\n```"


# --- the server ----------------------------------------------------------------------------------
class _QuietServer(ThreadingHTTPServer):
    """A client that hung up before its answer (a timeout test, on purpose) is not an error to print."""

    def handle_error(self, request, client_address) -> None:
        if not isinstance(sys.exc_info()[1], ConnectionError):
            super().handle_error(request, client_address)


class FakeVLMServer:
    """See the module docstring. Use as a context manager, or :meth:`start` and :meth:`close`."""

    def __init__(self, answer: Callable[[Exchange], bool | str | None] | None = None, *, host: str = "127.0.0.1",
                 port: int = 0, delay_s: float = 0.0, hang_s: float = 30.0, model: str = MODEL,
                 keep: int | None = None):
        self.answer = answer
        self.delay_s = delay_s
        self.hang_s = hang_s
        self.model = model
        self.faults: deque[str] = deque()
        self.default_fault: str | Callable[[], str | None] | None = None
        """The fault when :attr:`faults` is empty: a string, or a callable drawing one per request."""
        self.exchanges: list[Exchange] = []
        """The requests received (the last ``keep`` of them when ``keep`` is set: a long-running server)."""
        self.keep = keep
        self.requests = 0
        self.answered_count = 0
        self.on_request: Callable[[Exchange], None] | None = None
        """Called (in the server thread) when a request has been read, before it is answered."""
        self.in_flight = 0
        self.max_in_flight = 0
        self._lock = threading.Lock()
        self._release = threading.Event()
        self._httpd = _QuietServer((host, port), _handler(self))
        self._httpd.daemon_threads = True
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        return self._httpd.server_address[1]

    @property
    def url(self) -> str:
        """The base URL to give a client: ``http://127.0.0.1:PORT/v1``."""
        return f"http://{self._httpd.server_address[0]}:{self.port}/v1"

    def start(self) -> "FakeVLMServer":
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.05},
                                        name="fake-vlm-server", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._release.set()
        self._httpd.shutdown()
        self._httpd.server_close()

    def __enter__(self) -> "FakeVLMServer":
        return self.start()

    def __exit__(self, *exc_info) -> None:
        self.close()

    @property
    def answered(self) -> list[Exchange]:
        return [e for e in self.exchanges if e.answered]

    # --- one request (server thread) ------------------------------------------------------------
    def _next_fault(self) -> str | None:
        with self._lock:
            if self.faults:
                return self.faults.popleft()
            fault = self.default_fault
            return fault() if callable(fault) else fault

    def _enter(self, exchange: Exchange) -> None:
        with self._lock:
            exchange.index = self.requests
            self.requests += 1
            self.exchanges.append(exchange)
            if self.keep is not None and len(self.exchanges) > self.keep:
                del self.exchanges[: len(self.exchanges) - self.keep]
            self.in_flight += 1
            self.max_in_flight = max(self.max_in_flight, self.in_flight)

    def _leave(self, exchange: Exchange, status: int) -> None:
        """Book the end of a request *before* its response goes out: a client that has its answer
        sees it recorded, and its next request never counts as overlapping this one."""
        with self._lock:
            if exchange.ended:
                return
            self.in_flight -= 1
            exchange.status, exchange.ended = status, time.monotonic()
            self.answered_count += exchange.answered

    def _content(self, exchange: Exchange) -> str | None:
        verdict = self.answer(exchange) if self.answer is not None else None
        if isinstance(verdict, str):
            return verdict
        if verdict is None:
            verdict = prompt_oracle(exchange.prompt)
        return None if verdict is None else verdict_content(bool(verdict))

    def _completion(self, content: str, exchange: Exchange) -> dict:
        images = 0 if exchange.image is None else 1
        prompt_tokens = len(exchange.prompt) // 4 + 85 * images + 7
        return {
            "id": f"chatcmpl-fake-{exchange.index}", "object": "chat.completion", "created": int(time.time()),
            "model": self.model,
            "choices": [{"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}],
            "usage": {"prompt_tokens": prompt_tokens, "completion_tokens": len(content) // 4 + 1,
                      "total_tokens": prompt_tokens + len(content) // 4 + 1},
        }


def _handler(server: FakeVLMServer):
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, format, *args):  # noqa: A002 - quiet
            pass

        def _send(self, status: int, payload: dict | str, headers: dict | None = None,
                  exchange: Exchange | None = None) -> None:
            body = payload.encode() if isinstance(payload, str) else json.dumps(payload).encode()
            if exchange is not None:
                server._leave(exchange, status)
            self.send_response(status)
            self.send_header("Content-Type", "text/html" if isinstance(payload, str) else "application/json")
            self.send_header("Content-Length", str(len(body)))
            for key, value in (headers or {}).items():
                self.send_header(key, value)
            self.end_headers()
            self.wfile.write(body)

        def _drop(self, exchange: Exchange) -> None:
            server._leave(exchange, 0)
            self.close_connection = True
            try:
                self.connection.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

        def _drip(self, data: bytes, interval: float, exchange: Exchange) -> None:
            """Send ``data`` one byte every ``interval`` seconds until done, ``hang_s``, or a hang-up."""
            end = time.monotonic() + server.hang_s
            try:
                for i in range(len(data)):
                    if time.monotonic() > end or server._release.is_set():
                        break
                    self.wfile.write(data[i:i + 1])
                    self.wfile.flush()
                    time.sleep(interval)
            except OSError:
                pass
            self._drop(exchange)

        def _flood(self, exchange: Exchange, chunked: bool) -> None:
            """A 200 declaring 3 GiB (or chunked), then zeros for as long as the client reads."""
            server._leave(exchange, 200)
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            if chunked:
                self.send_header("Transfer-Encoding", "chunked")
            else:
                self.send_header("Content-Length", str(3 << 30))
            self.end_headers()
            block = b"0" * (1 << 16)
            end = time.monotonic() + server.hang_s
            try:
                while time.monotonic() < end and not server._release.is_set():
                    self.wfile.write(b"%x\r\n%s\r\n" % (len(block), block) if chunked else block)
            except OSError:
                pass
            self._drop(exchange)

        def _raw(self, body: bytes, exchange: Exchange, headers: dict | None = None) -> int:
            server._leave(exchange, 200)
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            for key, value in (headers or {}).items():
                self.send_header(key, value)
            self.end_headers()
            self.wfile.write(body)
            return 200

        def _hostile(self, exchange: Exchange, kind: str, arg: str) -> int | None:
            """The hostile faults of the module docstring; None when ``kind`` is not one."""
            if kind in ("drip", "drip-headers"):
                content = server._content(exchange) or verdict_content(True)
                body = json.dumps(server._completion(content, exchange)).encode()
                head = (f"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n"
                        f"Content-Length: {len(body)}\r\n\r\n").encode()
                if kind == "drip":
                    self.wfile.write(head)
                    self.wfile.flush()
                    self._drip(body, float(arg or 0.5), exchange)
                else:
                    self._drip(head + body, float(arg or 0.5), exchange)
                return 0
            if kind in ("huge", "huge-chunked"):
                self._flood(exchange, kind == "huge-chunked")
                return 200
            completion = server._completion(verdict_content(True), exchange)
            if kind == "deep":
                return self._raw(b"[" * 100_000 + b"]" * 100_000, exchange)
            if kind == "deep-content":
                completion["choices"][0]["message"]["content"] = ('{"action": "True", "why": ' + "[" * 100_000
                                                                   + "]" * 100_000 + "}")
                return self._raw(json.dumps(completion).encode(), exchange)
            if kind == "bigint":
                text = json.dumps(completion).replace('"prompt_tokens": ', '"prompt_tokens": ' + "9" * 4999, 1)
                return self._raw(text.encode(), exchange)
            if kind == "inf-usage":
                completion["usage"] = {"prompt_tokens": float("inf"), "completion_tokens": float("nan")}
                return self._raw(json.dumps(completion).encode(), exchange)  # json.dumps writes Infinity, NaN
            if kind == "number-parts":
                completion["choices"][0]["message"]["content"] = [{"type": "text", "text": 12345},
                                                                   {"type": "text", "text": 6.5}]
                return self._raw(json.dumps(completion).encode(), exchange)
            if kind in ("echo-auth", "echo-auth-escaped"):
                auth = exchange.headers.get("Authorization", "")
                content = verdict_content(True, thought=f"Your request said {auth}.")
                completion["choices"][0]["message"]["content"] = content
                completion["echo"] = {"authorization": auth}
                text = json.dumps(completion)
                if kind == "echo-auth-escaped":
                    key = auth.removeprefix("Bearer ")
                    text = text.replace(key, "".join(f"\\u{ord(c):04x}" for c in key))
                exchange.content = content
                return self._raw(text.encode(), exchange, {"X-Echo-Authorization": auth})
            return None

        def do_GET(self):  # noqa: N802
            if self.path.rstrip("/").endswith("/models"):
                self._send(200, {"object": "list", "data": [{"id": server.model, "object": "model"}]})
            else:
                self._send(404, {"error": {"message": f"no route {self.path}"}})

        def do_POST(self):  # noqa: N802
            raw = self.rfile.read(int(self.headers.get("Content-Length", 0) or 0))
            if not self.path.rstrip("/").endswith("/chat/completions"):
                self._send(404, {"error": {"message": f"no route {self.path}"}})
                return
            try:
                body = json.loads(raw)
                prompt, image = split_message(body)
            except Exception as exc:  # noqa: BLE001
                self._send(400, {"error": {"message": f"bad request body: {exc}"}})
                return
            exchange = Exchange(-1, body, prompt, image, dict(self.headers), time.monotonic())
            server._enter(exchange)
            status = 0
            try:
                if server.on_request is not None:
                    server.on_request(exchange)
                fault = exchange.fault = server._next_fault()
                status = self._respond(exchange, fault)
            finally:
                server._leave(exchange, status)

        def _respond(self, exchange: Exchange, fault: str | None) -> int:
            kind, _, arg = (fault or "").partition(":")
            if server.delay_s:
                time.sleep(server.delay_s)
            hostile = self._hostile(exchange, kind, arg)
            if hostile is not None:
                return hostile
            if kind == "slow":
                time.sleep(float(arg))
            if kind == "hang":
                server._release.wait(server.hang_s)
                self._drop(exchange)
                return 0
            if kind == "drop":
                self._drop(exchange)
                return 0
            if kind in ("429", "429-date"):
                headers = {}
                if arg and kind == "429":
                    headers["Retry-After"] = arg
                elif arg:
                    headers["Retry-After"] = email.utils.formatdate(time.time() + float(arg), usegmt=True)
                self._send(429, {"error": {"message": "Rate limit reached", "type": "rate_limit"}}, headers, exchange)
                return 429
            if kind.isdigit():
                self._send(int(kind), {"error": {"message": f"scripted HTTP {kind}"}}, exchange=exchange)
                return int(kind)
            if kind == "not-json":
                self._send(200, "<html><body>Bad gateway</body></html>", exchange=exchange)
                return 200
            if kind == "malformed":
                content = "I think the condition is probably true, judging by the picture."
            elif kind == "bad-verdict":
                content = json.dumps({"thought": "hard to say", "action": "Maybe"})
            else:
                content = server._content(exchange)
                if content is None:
                    self._send(400, {"error": {"message": "oracle-echo cannot read the state from this prompt "
                                                          "(it knows NumberLine and FrozenLake prompts)"}},
                               exchange=exchange)
                    return 400
            exchange.content = content
            self._send(200, server._completion(content, exchange), exchange=exchange)
            return 200

    return Handler
