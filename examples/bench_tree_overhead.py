"""Tree overhead per tick: the py_trees executor alone, with answers precomputed.

Run: ``python examples/bench_tree_overhead.py [--ticks 20000]``. For each paper tree it ticks
the executor with a ``decide`` that only reads a precomputed random answer (so the figure is the
traversal plus bookkeeping, no model, no env) and prints microseconds per tick and per visited
condition, as the median of 5 repeats.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np

from cerl_deploy.executor import Executor
from cerl_deploy.tree import TreeSpec

TREES = Path(__file__).resolve().parent / "trees"


def bench(spec: TreeSpec, ticks: int, repeats: int = 5, seed: int = 0) -> tuple[float, float]:
    rng = np.random.default_rng(seed)
    answers = rng.random((ticks, len(spec.vocabulary))) < 0.5
    rows = [tuple(bool(x) for x in row) for row in answers]
    executor = Executor(spec)
    per_tick, visited = [], 0
    for _ in range(repeats):
        visited = 0
        start = time.perf_counter()
        for row in rows:
            visited += len(executor.tick(row.__getitem__).visits)
        per_tick.append((time.perf_counter() - start) / ticks)
    us = statistics.median(per_tick) * 1e6
    return us, us * ticks / max(1, visited)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=20000)
    args = parser.parse_args()
    print(f"{'tree':<20} {'nodes':>5} {'us/tick':>8} {'us/visited condition':>21}")
    for path in sorted(TREES.glob("*.json")):
        spec = TreeSpec.load(path)
        us, per_condition = bench(spec, args.ticks)
        print(f"{path.stem:<20} {len(spec.nodes):>5} {us:>8.1f} {per_condition:>21.1f}")


if __name__ == "__main__":
    main()
