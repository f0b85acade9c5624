import numpy as np
import torch

from cerl_deploy.tasks import make_env
from cerl_deploy.tasks.episodes import EVAL_SEED_BASE
from cerl_deploy.executor import Executor
from cerl_deploy.tree import TreeSpec
from tests.helpers.trees import TREES
from training.evaluate import evaluate
from training.label_store import LabelStore

FROZENLAKE = TreeSpec.load(TREES / "frozenlake.json")


class ConstantAnswers(torch.nn.Module):
    """Answers every query the same way, whatever the image: a policy that gets stuck."""

    def __init__(self, answers: np.ndarray):
        super().__init__()
        self.logits = torch.from_numpy(np.stack([~answers, answers], -1).astype(np.float32))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.logits.expand(len(images), -1, -1)

    def probs(self, images: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self(images), dim=-1)[..., 1]


def replay(answers: np.ndarray, episodes: int) -> tuple[float, float, float]:
    """Decision accuracy over all visits and over distinct pairs, and mean length, by a plain loop."""
    env, executor = make_env("frozenlake-4x4", image_size=16), Executor(FROZENLAKE)
    visits, distinct, lengths = [], {}, []
    for i in range(episodes):
        obs, _ = env.reset(seed=EVAL_SEED_BASE + i)
        done, steps = False, 0
        while not done:
            result = executor.tick(answers.__getitem__)
            for v in result.visits:
                agrees = bool(answers[v.query_id]) == env.answer(FROZENLAKE.vocabulary[v.query_id])
                visits.append(agrees)
                distinct[LabelStore.image_key(obs), v.query_id] = agrees
            obs, _, terminated, truncated, _ = env.step(env.action_index(result.action))
            done, steps = terminated or truncated, steps + 1
        lengths.append(steps)
    return float(np.mean(visits)), float(np.mean(list(distinct.values()))), float(np.mean(lengths))


def test_distinct_accuracy_counts_a_repeated_mistake_once():
    # "yes" to the two DOWN questions only: the agent walks down to the wall and pushes against it
    answers = np.array(["DOWN" in q for q in FROZENLAKE.vocabulary])
    result = evaluate(ConstantAnswers(answers), FROZENLAKE, "frozenlake-4x4", image_size=16, episodes=6, pool=4)
    accuracy, distinct, length = replay(answers, 6)
    assert length > 80  # most episodes run into the time limit
    assert result.mean_length == length
    assert np.isclose(result.decision_accuracy, accuracy) and np.isclose(result.distinct_decision_accuracy, distinct)
    assert result.distinct_decision_accuracy > result.decision_accuracy + 0.1  # the stuck repeats count once


def test_a_query_the_oracle_cannot_answer_leaves_the_accuracy_ungraded():
    # a custom tree labelled by a VLM may ask what the oracle does not know: evaluation still runs
    text = (TREES / "frozenlake.json").read_text()
    asked = FROZENLAKE.vocabulary[0]
    custom = TreeSpec.from_json(text.replace(asked, "Is the sky blue?"), source="custom.json")
    answers = np.array(["DOWN" in q for q in custom.vocabulary])
    result = evaluate(ConstantAnswers(answers), custom, "frozenlake-4x4", image_size=16, episodes=2, pool=2)
    assert np.isnan(result.decision_accuracy) and np.isnan(result.distinct_decision_accuracy)
    assert result.episodes == 2 and result.mean_length > 0
