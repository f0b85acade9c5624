"""How much ``--vlm-concurrency`` speeds up BC's label collection (expert episodes in lockstep).

    python -m examples.bench_label_collection [--budget 200] [--delay 0.2]

Buys ``--budget`` FrozenLake 4x4 labels from a local OpenAI-compatible server that answers with
the oracle's verdict after ``--delay`` seconds (a stand-in for a VLM's latency), one run per
concurrency, side by side, and prints labels per second and the pairs kept for BC.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from cerl_deploy.tree import TreeSpec
from cerl_deploy.experts.vlm.client import VLMClient, VLMConfig
from tests.helpers.fake_vlm_server import FakeVLMServer
from training.experts import LabelingSession
from training.imitation import collect_expert_episodes
from training.label_store import LabelStore
from cerl_deploy.experts.vlm.expert import VLMExpert
from cerl_deploy.tasks import get_task

TREE = Path(__file__).resolve().parent / "trees" / "frozenlake.json"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budget", type=int, default=200)
    parser.add_argument("--delay", type=float, default=0.2, help="seconds the server takes per answer")
    parser.add_argument("--concurrency", type=int, nargs="+", default=[1, 4, 8])
    args = parser.parse_args()
    spec = TreeSpec.load(TREE)
    print("| concurrency | labels | seconds | labels/s | episodes kept | pairs kept |\n|---|---|---|---|---|---|")
    with FakeVLMServer(delay_s=args.delay) as server:
        for k in args.concurrency:
            client = VLMClient(VLMConfig(server.url, "oracle-echo", concurrency=k), seed=0)
            with tempfile.TemporaryDirectory() as folder, LabelStore.open(Path(folder) / "labels.sqlite") as store:
                session = LabelingSession(VLMExpert(client, get_task("frozenlake-4x4").prompt_template()), store, budget=args.budget)
                start = time.perf_counter()
                _, stats = collect_expert_episodes("frozenlake-4x4", spec, session, 64, seed=0, parallel=k)
                seconds, spent = time.perf_counter() - start, session.spent
            client.close()
            print(f"| {k} | {spent} | {seconds:.1f} | {spent / seconds:.1f} | "
                  f"{stats.successful_episodes}/{stats.episodes} | {stats.pairs_kept} |")


if __name__ == "__main__":
    main()
