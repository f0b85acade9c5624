"""Env steps per second of the training vector env: in this process, in N worker processes, or one
process per env (issue 20, ``cerl-train --env-workers N``).

    python examples/bench_env_workers.py --env frozenlake-4x4 --env babyai-goto --workers 1 --workers 2

Random actions on ``--num-envs`` envs at the training image size, the variants in alternating
rounds (this machine's speed drifts), the median of the rounds printed per variant. The model and
the tree are left out: this is the env stepping that the workers take off the trainer's process.
"""

from __future__ import annotations

import statistics
import time

import click
import numpy as np

from training.rollout import make_vector_env


def steps_per_second(vec, steps: int, seed: int) -> float:
    rng = np.random.default_rng(seed)
    vec.reset(seed=seed)
    start = time.perf_counter()
    for _ in range(steps):
        vec.step(rng.integers(0, vec.single_action_space.n, size=vec.num_envs))
    return steps * vec.num_envs / (time.perf_counter() - start)


@click.command()
@click.option("--env", "tasks", multiple=True, default=("frozenlake-4x4",), show_default=True)
@click.option("--workers", multiple=True, type=click.IntRange(min=1), default=(1, 2), show_default=True,
              help="Worker process counts to try (besides in-process and one per env).")
@click.option("--num-envs", type=click.IntRange(min=1), default=16, show_default=True)
@click.option("--image-size", type=click.IntRange(min=6), default=64, show_default=True)
@click.option("--steps", type=click.IntRange(min=1), default=64, show_default=True, help="Vector steps per round.")
@click.option("--rounds", type=click.IntRange(min=1), default=3, show_default=True)
def main(tasks, workers, num_envs, image_size, steps, rounds) -> None:
    variants = [("in process (sync)", "sync", None)]
    variants += [(f"{n} worker{'s' if n > 1 else ''}", "async", n) for n in workers if n < num_envs]
    variants.append((f"one per env ({num_envs}, AsyncVectorEnv)", "async", None))
    print(f"| task | vector env | env steps/s (median of {rounds} rounds) | rounds |")
    print("|---|---|---|---|")
    for task in tasks:
        envs = {label: make_vector_env(task, num_envs, image_size, mode, n) for label, mode, n in variants}
        try:
            for vec in envs.values():  # warm-up: worker start-up and first renders
                steps_per_second(vec, 4, seed=0)
            rates = {label: [] for label in envs}
            for r in range(rounds):
                for label, vec in envs.items():
                    rates[label].append(steps_per_second(vec, steps, seed=r))
        finally:
            for vec in envs.values():
                vec.close()
        for label, values in rates.items():
            shown = ", ".join(f"{v:.0f}" for v in values)
            print(f"| {task} | {label} | {statistics.median(values):.0f} | {shown} |")


if __name__ == "__main__":
    main()
