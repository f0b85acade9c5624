"""The noisy oracle: a seeded flip rate, optionally per query, for training and for cerl-run."""

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cerl_deploy.cli.run import main as run_main
from cerl_deploy.tasks import make_env
from cerl_deploy.experts import make_expert
from cerl_deploy.experts.answerer import ExpertAnswerer
from cerl_deploy.tasks.episodes import AnswererStepper, run_episodes
from cerl_deploy.errors import CerlError
from cerl_deploy.experts.noise import LabelNoise, parse_query_rate
from cerl_deploy.tree import TreeSpec
from cerl_deploy.experts.base import LabelRequest
from cerl_deploy.experts.oracle import OracleExpert

TREE = Path(__file__).resolve().parents[2] / "examples" / "trees" / "frozenlake.json"
RIGHT = "Does moving RIGHT lead to a non-hole tile?"


def test_query_rates_parse_at_the_last_equals_sign():
    assert parse_query_rate("Is '=' allowed?=0.3") == ("Is '=' allowed?", 0.3)
    for bad in ("no rate", "=0.3", "q=1.5", "q=abc"):
        with pytest.raises(CerlError):
            parse_query_rate(bad)
    noise = LabelNoise.from_options(0.1, ["a=0.5", "b=0"])
    assert noise.rate_for("a") == 0.5 and noise.rate_for("b") == 0 and noise.rate_for("c") == 0.1
    assert LabelNoise().tag() == "" and LabelNoise(0.1).tag() == "-noise0.1"
    assert noise.tag().startswith("-noise0.1-q") and noise.tag() != LabelNoise.from_options(0.1, ["a=0.4"]).tag()
    with pytest.raises(CerlError, match="not a query of"):
        noise.check_queries(["a", "c"])


def test_per_query_rates_flip_only_their_query():
    requests = [LabelRequest(np.full((2, 2, 3), i % 256, np.uint8), q, oracle=lambda: True)
                for i in range(3000) for q in ("a", "b")]
    expert = OracleExpert(0.0, seed=3, per_query={"a": 0.3})
    flipped = np.array([not ans.label for ans in expert.answer(requests)])
    queries = np.array([r.query for r in requests])
    assert abs(flipped[queries == "a"].mean() - 0.3) < 0.04 and not flipped[queries == "b"].any()
    assert expert.name.startswith("oracle-noise0-q")
    uniform = OracleExpert(0.2, seed=7)  # a uniform rate draws exactly as before per-query rates existed
    legacy = np.random.default_rng(7).random(len(requests)) < 0.2
    assert np.array_equal([not a.label for a in uniform.answer(requests)], legacy)


def oracle(env, spec, noise, seed=0):
    """The oracle expert of ``cerl-run --expert oracle --expert-noise``, answering tick by tick."""
    return ExpertAnswerer(make_expert("oracle", noise=noise, seed=seed), env, spec)


def test_noisy_oracle_answerer_in_episodes():
    env = make_env("frozenlake-4x4", image_size=16)
    spec = TreeSpec.load(TREE)
    clean = run_episodes(env, spec, oracle(env, spec, LabelNoise()), 10, check_oracle=True)
    same = run_episodes(env, spec, oracle(env, spec, LabelNoise(0.0), seed=1), 10, check_oracle=True)
    assert same.success_rate == clean.success_rate == 1.0 and same.decision_accuracy == 1.0
    noisy = run_episodes(env, spec, AnswererStepper(spec, oracle(env, spec, LabelNoise(0.3), seed=1)),
                         10, check_oracle=True)
    assert 0.5 < noisy.decision_accuracy < 0.9
    always = oracle(env, spec, LabelNoise(0.0, {RIGHT: 1.0}))
    obs, _ = env.reset(seed=0)
    decide = always.begin_tick(obs)
    assert decide(spec.query_id(RIGHT)) != env.answer(RIGHT)
    other = spec.vocabulary[0] if spec.vocabulary[0] != RIGHT else spec.vocabulary[1]
    assert decide(spec.query_id(other)) == env.answer(other)


def test_cerl_run_noise_flags(tmp_path):
    args = ["--tree", str(TREE), "--env", "frozenlake-4x4", "--image-size", "16", "--episodes", "10"]
    result = CliRunner().invoke(run_main, [*args, "--expert-noise", "0.2", "--expert-seed", "4",
                                           "--json", str(tmp_path / "r.json")])
    assert result.exit_code == 0, result.output
    data = json.loads((tmp_path / "r.json").read_text())
    assert data["expert"] == "oracle-noise0.2" and data["expert_seed"] == 4 and data["decision_accuracy"] < 1
    bad = CliRunner().invoke(run_main, [*args, "--expert-noise-query", "Is it raining?=0.5"])
    assert bad.exit_code == 2 and "not a query of" in bad.output
