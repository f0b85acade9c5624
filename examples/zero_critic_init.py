"""Train with the critic's last layer zeroed at initialisation (V == 0 before any update).

The experiment behind the README's finding on RL_b: for every decision of a step but the last,
RL_b's reward is zero, so its advantage is made of critic values alone, and the critic's initial
errors steer the policy before any reward does. Zeroing the critic's output layer removes those
errors and leaves everything else (the actor starts identical: the same random draws are made).

    python examples/zero_critic_init.py --method rl_b --seed 1 --minibatches 4 --iterations 80 --out runs/zero_critic/rl_b_seed1

Not a ``cerl-train`` option: the paper initialises every layer orthogonally, and the project
keeps that. The run folder is an ordinary one (metrics.jsonl, learning_curve.png, model.pt).
"""

from __future__ import annotations

import click
import torch

from cerl_deploy.tasks import TASKS
from training.config import TrainArgs
from training.model import ConditionClassifier
from training.train import train


def zero_critic_output(init):
    def patched(self: ConditionClassifier) -> None:
        init(self)  # the usual draws first, so every other weight is what it would have been
        torch.nn.init.zeros_(self.critic[-1].weight)

    return patched


@click.command()
@click.option("--env", "task", type=click.Choice(list(TASKS)), default="frozenlake-4x4", show_default=True)
@click.option("--method", type=click.Choice(["rl_b", "rl_f"]), default="rl_b", show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--minibatches", type=click.IntRange(min=1), default=None, help="As cerl-train's --minibatches.")
@click.option("--iterations", type=click.IntRange(min=1), default=None, help="PPO iterations (default: the profile's).")
@click.option("--threads", type=click.IntRange(min=1), default=1, show_default=True)
@click.option("--out", type=click.Path(file_okay=False), required=True)
def main(task, method, seed, minibatches, iterations, threads, out) -> None:
    ConditionClassifier._init_orthogonal = zero_critic_output(ConditionClassifier._init_orthogonal)
    report = train(TrainArgs(task=task, method=method, seed=seed, out=out, num_minibatches=minibatches,
                             iterations=iterations, threads=threads))
    click.echo(f"{method} on {task}, seed {seed}, critic output zeroed at init: "
               f"{100 * report['success_rate']:.1f}% success, {100 * report['decision_accuracy']:.2f}% decision accuracy")


if __name__ == "__main__":
    main()
