"""examples/blackjack_win_rate.py: the exact win rate of the BlackJack oracle tree under the env's rules."""

import importlib.util
import sys
from pathlib import Path

import pytest

from cerl_deploy.tasks import make_env
from cerl_deploy.experts.answerer import ExpertAnswerer
from cerl_deploy.experts.oracle import OracleExpert
from cerl_deploy.tasks.episodes import EVAL_SEED_BASE, AnswererStepper, run_episodes
from cerl_deploy.stats import wilson_interval
from cerl_deploy.tree import TreeSpec

SCRIPT = Path(__file__).resolve().parents[2] / "examples" / "blackjack_win_rate.py"


@pytest.fixture(scope="module")
def bj():
    spec = importlib.util.spec_from_file_location("blackjack_win_rate", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop(spec.name, None)


def test_dealer_bust_rates_match_the_published_table(bj):
    # dealer stands on every 17, infinite deck, no peek for blackjack (standard bust-rate tables)
    for up, bust in {1: 0.1153, 2: 0.3536, 6: 0.4232, 7: 0.2623, 10: 0.2121}.items():
        scores = bj.dealer_scores(up)
        assert sum(scores.values()) == 1
        assert float(scores[0]) == pytest.approx(bust, abs=1e-4)


def test_oracle_tree_wins_38_95_percent_and_the_best_policy_43_2(bj):
    tree = bj.win_rate(bj.tree_policy())
    assert float(tree.win) == pytest.approx(0.38948, abs=1e-5)  # the figure in issue 20: 38.95%
    best = bj.best_outcome(lambda o: o.win)
    assert float(best.win) == pytest.approx(0.4316, abs=1e-4)  # issue 20: 43.2%
    assert best.win > tree.win and bj.best_outcome(lambda o: o.expected_reward).expected_reward >= tree.expected_reward


def test_exact_rate_agrees_with_dealt_hands_and_with_the_env(bj):
    policy = bj.tree_policy()
    exact = float(bj.win_rate(policy).win)
    mc = bj.monte_carlo(policy, 5_000, seed=0)
    low, high = wilson_interval(int(mc.win * 5_000), 5_000, 0.999)
    assert low <= exact <= high
    # the env itself, ticked by the executor with its oracle, on the first 100 evaluation episodes
    spec = TreeSpec.load(bj.TREE)
    env = make_env("blackjack", image_size=16)
    report = run_episodes(env, spec, AnswererStepper(spec, ExpertAnswerer(OracleExpert(), env, spec), profile_nodes=False), 100,
                          EVAL_SEED_BASE)
    wins = sum(e.success for e in report.episodes)
    low, high = wilson_interval(wins, 100, 0.999)
    assert low <= exact <= high
