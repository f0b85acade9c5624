"""Whole images against distinct 9x9 windows for one PPO-sized gradient step of Table 3's classifier (issue 20).

    python examples/bench_distinct_windows.py [--task frozenlake-4x4] [--image-size 64] [--batch 230]
                                              [--threads 1] [--rounds 3] [--steps 6]

A batch of distinct frames from random walks in the task's env, a factorized log-likelihood plus
a value loss, Adam. Both models start from the same weights and take the same steps, one on whole
images (``distinct_windows`` off), one through ``training.receptive_fields``; the variants run in
alternating rounds (this machine's speed drifts) and each round prints its median step time and
the ratio. The run ends with the share of distinct windows and the largest weight difference.
"""

from __future__ import annotations

import statistics
import time

import click
import numpy as np
import torch

from training import receptive_fields
from training.model import ClassifierConfig, ConditionClassifier
from training.rollout import make_vector_env


def walk_frames(task: str, image_size: int, batch: int, seed: int = 0) -> torch.Tensor:
    """``batch`` distinct frames of random walks on 16 envs, uint8 ``[batch, S, S, 3]``."""
    env = make_vector_env(task, 16, image_size)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    seen: dict[bytes, np.ndarray] = {}
    for _ in range(10_000):
        for frame in obs:
            seen.setdefault(frame.tobytes(), frame)
        if len(seen) >= batch:
            break
        obs, *_ = env.step(rng.integers(0, env.single_action_space.n, size=16))
    env.close()
    return torch.from_numpy(np.stack(list(seen.values())[:batch]))


def make_model(config: ClassifierConfig, windows: bool) -> tuple[ConditionClassifier, torch.optim.Optimizer]:
    torch.manual_seed(0)
    model = ConditionClassifier(config).to(memory_format=torch.channels_last)
    model.distinct_windows = windows
    return model, torch.optim.Adam(model.parameters(), lr=2.5e-4)


def gradient_step(model, optimizer, images: torch.Tensor, decisions: torch.Tensor) -> None:
    logits, value = model.logits_and_value(images)
    loss = -torch.log_softmax(logits, dim=-1).gather(-1, decisions[..., None]).sum() + value.square().mean()
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()


@click.command()
@click.option("--task", default="frozenlake-4x4", show_default=True, help="Built-in task whose frames to use.")
@click.option("--image-size", default=64, show_default=True)
@click.option("--batch", default=230, show_default=True, help="Distinct frames per minibatch.")
@click.option("--queries", default=8, show_default=True)
@click.option("--threads", default=1, show_default=True)
@click.option("--rounds", default=3, show_default=True)
@click.option("--steps", default=6, show_default=True, help="Steps per variant and round.")
def main(task: str, image_size: int, batch: int, queries: int, threads: int, rounds: int, steps: int) -> None:
    torch.set_num_threads(threads)
    images = walk_frames(task, image_size, batch)
    decisions = torch.randint(0, 2, (len(images), queries), generator=torch.Generator().manual_seed(0))
    config = ClassifierConfig(vocab_size=queries, image_size=image_size)
    variants = {"whole images": make_model(config, False), "windows": make_model(config, True)}
    for model, optimizer in variants.values():
        gradient_step(model, optimizer, images, decisions)  # warm-up
    for round_ in range(1, rounds + 1):
        medians = {}
        for name, (model, optimizer) in variants.items():
            times = []
            for _ in range(steps):
                start = time.perf_counter()
                gradient_step(model, optimizer, images, decisions)
                times.append(time.perf_counter() - start)
            medians[name] = statistics.median(times)
        print(f"round {round_}: " + ", ".join(f"{name} {seconds:.3f} s" for name, seconds in medians.items())
              + f" per step, ratio {medians['whole images'] / medians['windows']:.2f}x")
    found = receptive_fields.distinct_windows(images)
    share = f"{len(found[0]):,} of {found[1].numel():,}" if found else "none found (cells hardly repeat)"
    print(f"{len(images)} frames of {task} at {image_size}x{image_size}: distinct windows {share}")
    (plain, _), (windowed, _) = variants.values()
    gap = max((a - b).abs().max().item() for a, b in zip(plain.parameters(), windowed.parameters()))
    print(f"largest weight difference after the same {1 + rounds * steps} steps: {gap:.2e}")


if __name__ == "__main__":
    main()
