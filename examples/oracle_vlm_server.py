"""A local OpenAI-compatible VLM server that answers with the oracle's verdict ("oracle-echo").

It stands in for GPT-4.1-mini behind the API (no model, no network): it reads the state and the
condition from the paper's prompt (NumberLine and FrozenLake prompts carry the whole state in
their text), asks the env's oracle, and answers ``{"thought": ..., "action": "True"|"False"}`` in
a code fence, with a ``usage`` block, exactly as a Chat Completions server does. Optional chaos
makes it an imperfect or unreliable expert.

    python -m examples.oracle_vlm_server --port 8000 &
    cerl-train --env frozenlake-4x4 --method bc --expert vlm \\
        --vlm-base-url http://127.0.0.1:8000/v1 --vlm-model oracle-echo --out runs/vlm-bc

    # an unreliable one: 10% wrong verdicts, 5% unreadable answers, 5% HTTP 500, 5% 429
    python -m examples.oracle_vlm_server --port 8000 --flip 0.1 --malformed 0.05 --error 0.05 --rate-limit 0.05
"""

from __future__ import annotations

import argparse
import random
import signal
import sys
import threading

# The fake server is a test fixture; run this from the repository root (`python -m examples...`).
from tests.helpers.fake_vlm_server import FakeVLMServer, prompt_oracle


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000, help="0 picks a free port (printed)")
    parser.add_argument("--delay", type=float, default=0.0, help="seconds before every answer")
    parser.add_argument("--flip", type=float, default=0.0, help="probability of answering the wrong verdict")
    parser.add_argument("--malformed", type=float, default=0.0, help="probability of an answer with no JSON")
    parser.add_argument("--error", type=float, default=0.0, help="probability of an HTTP 500")
    parser.add_argument("--rate-limit", type=float, default=0.0, help="probability of an HTTP 429 (Retry-After: 1)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    rng, lock = random.Random(args.seed), threading.Lock()

    def draw() -> float:
        with lock:
            return rng.random()

    def answer(exchange):
        truth = prompt_oracle(exchange.prompt)
        return None if truth is None else truth != (draw() < args.flip)

    def chaos():
        roll = draw()
        for fault, p in (("500", args.error), ("429:1", args.rate_limit), ("malformed", args.malformed)):
            if roll < p:
                return fault
            roll -= p
        return None

    server = FakeVLMServer(answer, host=args.host, port=args.port, delay_s=args.delay, keep=0)
    server.default_fault = chaos
    server.start()
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # kill PID stops it like Ctrl-C
    print(f"oracle-echo VLM server at {server.url} (model name: oracle-echo); Ctrl-C stops it", flush=True)
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
    print(f"served {server.requests} requests ({server.answered_count} answered)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
