"""Eager PyTorch against ``torch.compile`` for one PPO-sized gradient step of the classifier (issue 20).

    python examples/bench_compile_step.py [--batch 230] [--image-size 64] [--threads 1] [--rounds 3]

The classifier of the CPU profile (8 queries), a batch of random frames and decisions, a
factorized log-likelihood plus a value loss, Adam. Both models start from the same weights and
take the same steps; the variants run in alternating rounds (this machine's speed drifts) and
each round prints its median step time. The first compiled step includes the compilation.
"""

from __future__ import annotations

import statistics
import time

import click
import torch

from training.model import ClassifierConfig, ConditionClassifier


def make_model(config: ClassifierConfig) -> tuple[ConditionClassifier, torch.optim.Optimizer]:
    torch.manual_seed(0)
    model = ConditionClassifier(config)
    return model, torch.optim.Adam(model.parameters(), lr=2.5e-4)


def gradient_step(forward, optimizer, images: torch.Tensor, decisions: torch.Tensor) -> float:
    logits, value = forward(images)
    log_likelihood = torch.log_softmax(logits, dim=-1).gather(-1, decisions[..., None]).sum()
    loss = -log_likelihood + value.square().mean()
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    return loss.item()


@click.command()
@click.option("--batch", default=230, show_default=True, help="Distinct frames per minibatch.")
@click.option("--image-size", default=64, show_default=True)
@click.option("--queries", default=8, show_default=True)
@click.option("--threads", default=1, show_default=True)
@click.option("--rounds", default=3, show_default=True)
@click.option("--steps", default=6, show_default=True, help="Steps per variant and round.")
def main(batch: int, image_size: int, queries: int, threads: int, rounds: int, steps: int) -> None:
    torch.set_num_threads(threads)
    config = ClassifierConfig(vocab_size=queries, image_size=image_size)
    generator = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (batch, image_size, image_size, 3), dtype=torch.uint8, generator=generator)
    decisions = torch.randint(0, 2, (batch, queries), generator=generator)
    eager, eager_opt = make_model(config)
    compiled, compiled_opt = make_model(config)
    compiled_forward = torch.compile(compiled.logits_and_value)
    start = time.perf_counter()
    gradient_step(compiled_forward, compiled_opt, images, decisions)
    print(f"compilation and first compiled step: {time.perf_counter() - start:.1f} s")
    gradient_step(eager.logits_and_value, eager_opt, images, decisions)
    variants = (("eager", eager.logits_and_value, eager_opt), ("compiled", compiled_forward, compiled_opt))
    for round_ in range(1, rounds + 1):
        for name, forward, optimizer in variants:
            times = []
            for _ in range(steps):
                start = time.perf_counter()
                gradient_step(forward, optimizer, images, decisions)
                times.append(time.perf_counter() - start)
            print(f"round {round_}: {name:8s} median {statistics.median(times):.3f} s per step")
    gap = max((a - b).abs().max().item() for a, b in zip(eager.parameters(), compiled.parameters()))
    print(f"largest weight difference after the same steps: {gap:.2e}")


if __name__ == "__main__":
    main()
