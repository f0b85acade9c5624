"""--loop-labels: the RL phase's rounds that label the states where the greedy policy loops."""

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from cerl_deploy.experts.oracle import OracleExpert
from cerl_deploy.tasks import make_env
from cerl_deploy.tree import TreeSpec
from tests.helpers.trees import TREES
from training.cli import main
from training.config import TrainArgs
from training.experts import LabelingSession
from training.label_store import LabelStore
from training.loop_labels import LoopLabels, label_loops, round_iterations, round_limit, round_seeds
from training.table import row_overrides

FROZENLAKE = TreeSpec.load(TREES / "frozenlake.json")
QUERY = {name: query for name, query in zip(
    ("RIGHT is non-hole", "RIGHT is on valid path", "DOWN is non-hole", "DOWN is on valid path", "LEFT is non-hole",
     "LEFT is on valid path", "UP is non-hole", "UP is on valid path"), FROZENLAKE.vocabulary)}


class FixedAnswers(torch.nn.Module):
    """A policy that answers True to the given queries on every image, False to the others."""

    def __init__(self, *true_queries: str):
        super().__init__()
        self.register_buffer("p", torch.tensor([float(q in true_queries) for q in FROZENLAKE.vocabulary]))

    def probs(self, images: torch.Tensor) -> torch.Tensor:
        return self.p.expand(len(images), -1)


def start_state(seed: int):
    env = make_env("frozenlake-4x4", image_size=16)
    obs, _ = env.reset(seed=seed)
    return env, obs


def test_round_schedule_spreads_the_held_back_labels_over_the_evaluations_before_the_last():
    assert round_iterations(80, 5) == list(range(5, 80, 5)) and len(round_iterations(80, 5)) == 15
    assert round_iterations(10, 5) == [5] and round_iterations(5, 5) == []
    assert [round_limit(3000, 300, r, 15) for r in (1, 2, 15)] == [2720, 2740, 3000]
    assert round_limit(100, 10, 1, 3) == 94  # ceil(10 / 3) = 4
    seeds = round_seeds(0, 5, 50)
    assert seeds == round_seeds(0, 5, 50) and seeds != round_seeds(0, 10, 50) and seeds != round_seeds(1, 5, 50)
    assert all(0 <= s < 1_000_000 for s in seeds)  # training seeds, below EVAL_SEED_BASE


def test_a_policy_pressing_against_the_wall_gets_the_oracles_answers_on_that_state_once(tmp_path):
    # UP from the start corner stays put: the image repeats at once, a cycle of one state.
    model = FixedAnswers(QUERY["UP is non-hole"], QUERY["UP is on valid path"])
    env, obs = start_state(7)
    truth = {q: bool(env.answer(q)) for q in FROZENLAKE.vocabulary}
    with LabelStore.open(tmp_path / "labels.sqlite") as store:
        session = LabelingSession(OracleExpert(), store, budget=100)
        kept = set()
        done = label_loops(model, "frozenlake-4x4", FROZENLAKE, session, 16, [7, 7], limit=100, kept=kept)
        assert (done.episodes, done.looping) == (2, 2)  # the same map twice: both episodes stick in the corner
        assert done.labels_bought == session.spent == 5  # the tree's five visits there, bought once
        assert [FROZENLAKE.vocabulary[q] for _, q, _ in done.rows] == [
            QUERY[n] for n in ("RIGHT is non-hole", "DOWN is non-hole", "LEFT is non-hole", "UP is non-hole",
                               "UP is on valid path")]
        for image, query_id, label in done.rows:
            assert np.array_equal(image, obs) and label == truth[FROZENLAKE.vocabulary[query_id]]
        again = label_loops(model, "frozenlake-4x4", FROZENLAKE, session, 16, [7], limit=100, kept=kept)
        assert (again.looping, again.labels_bought, again.rows) == (1, 0, [])  # kept already: not added twice
    assert done.metrics() == {"loop/episodes": 2, "loop/looping_episodes": 2, "loop/labels_bought": 5,
                              "loop/new_pairs": 5}


def test_a_round_stops_buying_at_its_limit_and_a_policy_that_does_not_loop_buys_nothing(tmp_path):
    with LabelStore.open(tmp_path / "labels.sqlite") as store:
        session = LabelingSession(OracleExpert(), store, budget=100)
        store_before = session.spent
        up = FixedAnswers(QUERY["UP is non-hole"], QUERY["UP is on valid path"])
        done = label_loops(up, "frozenlake-4x4", FROZENLAKE, session, 16, [1], limit=2, kept=set())
        assert done.labels_bought == session.spent == 2 and len(done.rows) == 2
        # on the maps of seeds 3 and 5, going DOWN from the start ends in a hole: no image repeats
        down = FixedAnswers(QUERY["DOWN is non-hole"], QUERY["DOWN is on valid path"])
        done = label_loops(down, "frozenlake-4x4", FROZENLAKE, session, 16, [3, 5], limit=100, kept=set())
        assert (done.episodes, done.looping, done.labels_bought, done.rows) == (2, 0, 0, [])
        assert session.spent == store_before + 2


def test_the_rounds_pairs_are_saved_and_a_resume_keeps_those_up_to_its_state(tmp_path):
    model = FixedAnswers(QUERY["UP is non-hole"], QUERY["UP is on valid path"])
    path = tmp_path / "loop_pairs.npz"
    with LabelStore.open(tmp_path / "labels.sqlite") as store:
        session = LabelingSession(OracleExpert(), store, budget=12)
        loops = LoopLabels(path, budget=12, loop_labels=10, iterations=6, eval_interval=2, episodes=3, seed=0)
        assert loops.rounds == [2, 4] and loops.pairs() is None and not loops.due(6)
        first = loops.run(model, "frozenlake-4x4", FROZENLAKE, session, 16, iteration=2)
        assert first.looping == 3 and len(first.rows) == session.spent == 7  # round 1 of 2 fills up to 2 + 5
        assert path.exists()
        pairs = loops.pairs()
        assert len(pairs) == 7 and pairs.images.dtype == np.uint8
    at_2 = LoopLabels(path, 12, 10, 6, 2, 3, 0, start=2)
    assert len(at_2.pairs()) == 7 and at_2.kept == loops.kept
    assert np.array_equal(at_2.pairs().labels, pairs.labels) and np.array_equal(at_2.pairs().query_ids, pairs.query_ids)
    assert LoopLabels(path, 12, 10, 6, 2, 3, 0, start=1).pairs() is None  # round 2 is replayed after iteration 1
    assert LoopLabels(path, 12, 10, 6, 2, 3, 0, start=0).pairs() is None  # an RL phase from the start


def test_a_damaged_pairs_file_is_one_line_naming_it(tmp_path):
    from cerl_deploy.errors import CerlError

    path = tmp_path / "loop_pairs.npz"
    path.write_bytes(b"not a zip")
    with pytest.raises(CerlError, match=r"loop_pairs.npz: not a readable loop-labels file .*delete it and state.pt"):
        LoopLabels(path, 40, 10, 6, 2, 3, 0, start=2)
    np.savez(path, images=np.zeros((1, 2, 2, 3), np.uint8), query_ids=np.array([8]), labels=np.array([True]),
             iteration=np.array([2]))
    with pytest.raises(CerlError, match=r"query ids outside the tree's 8 queries"):
        LoopLabels(path, 40, 10, 6, 2, 3, 0, start=2, vocab_size=8)


@pytest.mark.parametrize("settings, message", [
    (dict(method="bc"), "--loop-labels needs an RL method with expert regularization"),
    (dict(method="rl_f", init="bc"), "--loop-labels needs an RL method with expert regularization"),
    (dict(method="cerl", budget=50, loop_labels=50), "leaves no labels of the budget"),
    (dict(method="cerl", iterations=5, eval_interval=5), "needs an evaluation before the last PPO iteration"),
    (dict(method="cerl", loop_episodes=0), "--loop-episodes is a number of episodes"),
    (dict(method="cerl", loop_share=1.0), "--loop-share is a share of the ER batch"),
])
def test_loop_labels_are_refused_where_they_cannot_work(settings, message):
    settings = {"loop_labels": 10, **settings}
    with pytest.raises(ValueError, match=message):
        TrainArgs(task="frozenlake-4x4", **settings).resolved()


def test_a_sweep_gives_the_loop_options_to_the_rows_with_er_only():
    overrides = {"loop_labels": 30, "loop_episodes": 5}
    assert row_overrides("init_BC + RL_f + ER 0.1 (CERL)", overrides) == overrides
    assert row_overrides("init_BC + RL_f + ER 1.0", overrides) == overrides
    assert row_overrides("BC", overrides) == {} and row_overrides("init_BC + RL_f (no ER)", overrides) == {}


def test_cerl_train_holds_the_loop_labels_back_from_bc_and_spends_them_in_rounds(tmp_path):
    out = tmp_path / "run"
    result = CliRunner().invoke(main, [
        "--env", "frozenlake-4x4", "--budget", "60", "--loop-labels", "20", "--loop-episodes", "8", "--loop-share", "0.25",
        "--iterations", "4", "--eval-interval", "1", "--eval-episodes", "2", "--image-size", "16", "--num-envs", "2",
        "--rollout-steps", "32", "--sup-epochs", "2", "--precision", "fp32", "--threads", "1", "--quiet",
        "--no-tensorboard", "--out", str(out)])
    assert result.exit_code == 0, result.output
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    collect = next(r for r in rows if r["phase"] == "bc" and "collect_episodes" in r)
    assert collect["labels_spent"] <= 40  # the imitation phase stops at the budget less the loop labels
    rounds = [r for r in rows if r["phase"] == "rl" and "loop/episodes" in r]
    assert [r["iteration"] for r in rounds] == [1, 2, 3]  # after every evaluation but the last
    for r in rounds:
        assert r["loop/episodes"] == 8 and 0 <= r["loop/looping_episodes"] <= 8 and "time/loop_labels_s" in r
    assert [r["labels_spent"] for r in rounds] == sorted(r["labels_spent"] for r in rounds)
    assert rounds[-1]["labels_spent"] <= 60 and rounds[-1]["loop/pairs"] == sum(r["loop/new_pairs"] for r in rounds)
    for r, limit in zip(rounds, (47, 54, 60)):  # 40 + ceil(20 r / 3)
        assert r["labels_spent"] <= limit
    report = json.loads((out / "report.json").read_text())
    assert report["labels_spent"] == rounds[-1]["labels_spent"]
    config = json.loads((out / "config.json").read_text())
    assert (config["loop_labels"], config["loop_episodes"], config["loop_share"]) == (20, 8, 0.25)
    if rounds[-1]["loop/pairs"]:
        assert (out / "loop_pairs.npz").exists()


def test_er_batches_draw_the_loop_pairs_for_their_share_and_d_sups_as_before():
    from training.supervised import LabeledPairs, SharedPairs

    def pairs(n, query):
        return LabeledPairs(np.zeros((n, 2, 2, 3), np.uint8), np.full(n, query, np.int64), np.ones(n, bool))

    base, extra = pairs(1000, 0), pairs(10, 1)
    shared = SharedPairs(base, extra, 0.25)
    assert len(shared) == 1010
    batch = shared.draw(np.random.default_rng(0), 64)
    assert len(batch) == 64 and (batch.query_ids == 1).sum() == 16  # a quarter from the 10 loop pairs
    # D_sup alone draws the rows the ER term drew before loop pairs existed: one integers() call
    index = np.random.default_rng(1).integers(0, 1000, size=64)
    drawn = LabeledPairs(base.images, np.arange(1000), base.labels).draw(np.random.default_rng(1), 64)
    assert np.array_equal(drawn.query_ids, index)


def test_each_loop_pair_is_drawn_about_share_times_batch_over_pairs_per_batch():
    """Drawn uniformly from 2,730 pairs a loop pair would come up 64 / 2730 times a batch; its share
    makes that 0.5 * 64 / 30."""
    from training.supervised import LabeledPairs, SharedPairs

    base = LabeledPairs(np.zeros((2700, 1, 1, 3), np.uint8), np.zeros(2700, np.int64), np.ones(2700, bool))
    extra = LabeledPairs(np.zeros((30, 1, 1, 3), np.uint8), np.arange(1, 31), np.zeros(30, bool))
    rng = np.random.default_rng(0)
    counts = np.zeros(31)
    for _ in range(200):
        np.add.at(counts, SharedPairs(base, extra, 0.5).draw(rng, 64).query_ids, 1)
    assert 150 < counts[1:].mean() < 275  # 200 * 32 / 30 = 213 draws per loop pair
    assert counts[0] == 200 * 32
