"""cerl-diagnose: invariants of the held-out diagnosis, the oracle as a perfect model, the report files."""

import json

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from cerl_deploy.tasks import TASKS, make_env
from cerl_deploy.tree import TreeSpec
from tests.helpers import own_envs
from training.cli import main as train_main
from training.diagnose import (SPLITS, Confusion, LabelCount, OraclePredictor, StateRecords, diagnose, diagnose_with,
                               repetition)
from training.diagnose_cli import main as diagnose_main
from training.label import main as label_main
from training.label_store import LabelStore
from training.train import default_tree

TINY = ["--image-size", "16", "--eval-episodes", "3", "--sup-epochs", "2", "--precision", "fp32", "--quiet"]


class _Wrong:
    """Answers every query with the opposite of the oracle: a model that is always wrong."""

    def __init__(self, vocabulary):
        self.oracle = OraclePredictor(vocabulary)

    def __call__(self, env, obs):
        return ~self.oracle(env, obs)


@pytest.fixture(scope="module")
def bc_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "bc"
    result = CliRunner().invoke(train_main, ["--task", "numberline", "--method", "bc", "--budget", "20",
                                             "--out", str(out), *TINY])
    assert result.exit_code == 0, result.output
    return out


@pytest.mark.parametrize("task", sorted(TASKS))
def test_the_oracle_as_the_model_is_graded_100_percent_on_every_task(task):
    spec = TreeSpec.load(default_tree(task))
    env = make_env(task, image_size=16)
    d = diagnose_with(env, spec, OraclePredictor(spec.vocabulary), episodes=2, task=task)
    for table in (d.visited, d.all_queries):
        for split in SPLITS:
            assert all(c.fp == c.fn == 0 for c in table[split])
    assert d.decision_accuracy("expert") == d.decision_accuracy("learner") == 1.0
    assert d.repetition.wrong == 0 and d.repetition.repeat_share_of_errors is None
    # the expert drives both rollouts alike: the same states, the same visits
    assert [c.n for c in d.visited["expert"]] == [c.n for c in d.visited["learner"]]


def test_confusion_counts_sum_to_the_visits_and_accuracies_stay_in_0_1(bc_run):
    d = diagnose(bc_run, episodes=3)
    report = json.loads((bc_run / "report.json").read_text())
    assert 0 <= d.decision_accuracy("learner") <= 1
    # the learner-driven rollout replays the run's own greedy evaluation: the same decision accuracy
    assert d.decision_accuracy("learner") == pytest.approx(report["decision_accuracy"])
    assert d.success_rate["learner"] == pytest.approx(report["success_rate"])
    for split in SPLITS:
        states = d.all_queries[split][0].n
        assert all(c.n == states for c in d.all_queries[split])  # every query labelled on every state
        assert all(c.n <= states for c in d.visited[split])
        for c in d.visited[split] + d.all_queries[split]:
            assert c.n == c.tp + c.fp + c.fn + c.tn
            assert c.accuracy is None or 0 <= c.accuracy <= 1
            assert c.n == 0 or c.interval[0] <= c.accuracy <= c.interval[1]
    rep = d.repetition
    assert rep.decisions == sum(c.n for c in d.visited["learner"])
    assert rep.wrong == sum(c.fp + c.fn for c in d.visited["learner"])
    assert rep.wrong == rep.wrong_first_visits + rep.wrong_repeats


def test_the_label_distribution_counts_the_store(bc_run):
    d = diagnose(bc_run, episodes=2)
    assert d.label_total == 20 == sum(c.true + c.false for c in d.labels)


def test_an_always_wrong_model_is_graded_0_and_its_loops_are_repeats():
    spec = TreeSpec.load(default_tree("frozenlake-4x4"))
    env = make_env("frozenlake-4x4", image_size=16)
    d = diagnose_with(env, spec, _Wrong(spec.vocabulary), episodes=3)
    assert d.decision_accuracy("learner") == 0.0 == d.decision_accuracy("expert")
    for split in SPLITS:
        assert all(c.tp == c.tn == 0 for c in d.all_queries[split])
    rep = d.repetition
    assert rep.wrong == rep.decisions and rep.wrong_repeats == rep.decisions - rep.first_visit_decisions


def test_repetition_splits_errors_on_a_revisited_image():
    # one episode, three ticks of one query: wrong, wrong again on the same image, then right
    records = StateRecords(truths=np.array([[True], [True], [True]]), predictions=np.array([[False], [False], [True]]),
                           visited=np.ones((3, 1), bool), repeated=np.array([[False], [True], [True]]),
                           episode=np.zeros(3, np.int64), successes=[False])
    rep = repetition(records)
    assert (rep.wrong, rep.wrong_first_visits, rep.wrong_repeats) == (2, 1, 1)
    assert rep.first_visit_accuracy == 0.0 and rep.accuracy == pytest.approx(1 / 3)
    assert (rep.episodes_with_repeats, rep.failed_episodes_with_repeats) == (1, 1)


def test_rare_and_absent_answers_are_flagged():
    assert LabelCount("q", 500, 0, None).flags == ["no False"]
    assert LabelCount("q", 980, 19, None).flags == ["rare False"]
    assert LabelCount("q", 0, 0, None).flags == ["never labelled"]
    assert LabelCount("q", 300, 200, None).flags == []
    assert Confusion.of(np.array([True, False, True]), np.array([True, True, False])) == Confusion(1, 1, 1, 0)


def test_cli_writes_the_report_the_plot_and_json(bc_run, tmp_path):
    json_path = tmp_path / "d.json"
    result = CliRunner().invoke(diagnose_main, [str(bc_run), "--episodes", "2", "--json", str(json_path)])
    assert result.exit_code == 0, result.output
    md = (bc_run / "diagnosis.md").read_text()
    assert "# Diagnosis: bc on numberline, budget 20 labels (20 bought)" in md and "TP / FP / FN / TN" in md
    assert "Settings: seed 0, image_size 16, image_encoder table3, bc_labels visited, bc_explore 0.0, sup_epochs 2" in md
    assert (bc_run / "diagnosis.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "![per-query accuracy](diagnosis.png)" in md  # the report shows its plot
    data = json.loads(json_path.read_text())
    assert data["task"] == "numberline" and len(data["queries"]) == 2 and data["label_total"] == 20
    quiet = CliRunner().invoke(diagnose_main, [str(bc_run), "--episodes", "1", "--quiet"])
    assert quiet.exit_code == 0 and quiet.output.startswith("wrote ")


def test_cli_on_an_own_env_with_an_oracle(tmp_path):
    tree = tmp_path / "corridor.json"
    tree.write_text(json.dumps({"type": "fallback", "name": "root", "children": [
        {"type": "sequence", "name": "go", "children": [
            {"type": "condition", "name": "right?", "function": own_envs.QUERY},
            {"type": "action", "name": "right", "function": "right"}]},
        {"type": "action", "name": "left", "function": "left"}]}))
    out = tmp_path / "run"
    trained = CliRunner().invoke(train_main, ["--env", "tests.helpers.own_envs:Corridor", "--oracle",
                                              "tests.helpers.own_envs:truth", "--tree", str(tree), "--method", "bc",
                                              "--budget", "10", "--out", str(out), *TINY])
    assert trained.exit_code == 0, trained.output
    result = CliRunner().invoke(diagnose_main, [str(out), "--episodes", "2"])
    assert result.exit_code == 0, result.output
    assert "right?" in (out / "diagnosis.md").read_text()


def test_cli_diagnoses_a_frames_run_in_the_env_given(tmp_path, bc_run):
    frames = tmp_path / "frames"  # the BC run's own labelled states, as annotators would hand them in
    frames.mkdir()
    with LabelStore.open(bc_run / "labels.sqlite") as store:
        rows = list(store.iter_rows())
    images = {}
    for row in rows:
        images.setdefault(row.image_key, row.image)
    names = {key: f"{i:03d}.png" for i, key in enumerate(images)}
    for key, image in images.items():
        Image.fromarray(image).save(frames / names[key])
    csv = tmp_path / "labels.csv"
    csv.write_text("frame,query,answer\n" + "".join(
        f"{names[r.image_key]},{r.query},{'true' if r.label else 'false'}\n" for r in rows))
    tree = str(default_tree("numberline"))
    runner = CliRunner()
    assert runner.invoke(label_main, [str(frames), "--tree", tree, "--labels", str(csv), "--image-size", "0",
                                      "--out", str(tmp_path / "lab")]).exit_code == 0
    run = tmp_path / "frames_run"
    trained = runner.invoke(train_main, ["--frames", str(tmp_path / "lab"), "--tree", tree, "--method", "bc",
                                         "--sup-epochs", "2", "--precision", "fp32", "--quiet", "--out", str(run)])
    assert trained.exit_code == 0, trained.output
    refused = runner.invoke(diagnose_main, [str(run)])
    assert refused.exit_code == 2 and "recorded frames (--frames) has no env; name the one" in refused.output
    result = runner.invoke(diagnose_main, [str(run), "--env", "numberline", "--episodes", "2", "--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["task"] == "numberline" and data["label_total"] == len(rows)
    other = runner.invoke(diagnose_main, [str(bc_run), "--env", "frozenlake-4x4"])
    assert other.exit_code == 2 and "--env is for runs on recorded frames" in other.output


def test_cli_bad_run_folders_are_one_line_exit_2(tmp_path, bc_run):
    runner = CliRunner()
    missing = runner.invoke(diagnose_main, [str(tmp_path / "nothing")])
    assert missing.exit_code == 2 and missing.output.strip() == f"Error: {tmp_path / 'nothing'}: no such run folder"
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "config.json").write_text('{"task": "numberline"}')
    half = runner.invoke(diagnose_main, [str(tmp_path / "half")])
    assert half.exit_code == 2 and "model.pt: missing" in half.output and len(half.output.strip().splitlines()) == 1
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "model.pt").write_bytes((bc_run / "model.pt").read_bytes())
    (bad / "config.json").write_text('{"task": 3}')
    wrong = runner.invoke(diagnose_main, [str(bad)])
    assert wrong.exit_code == 2 and "config.json: $.task" in wrong.output


def test_cli_help_and_version():
    runner = CliRunner()
    help_text = runner.invoke(diagnose_main, ["--help"]).output
    assert "Examples:" in help_text and "--json" in help_text and "--quiet" in help_text
    version = runner.invoke(diagnose_main, ["--version"])
    assert version.exit_code == 0 and version.output.startswith("cerl-diagnose ")


def test_the_report_names_daggers_mixture_schedule_for_dagger_runs_only():
    from training.config import TrainArgs
    from training.diagnose import run_settings

    dagger = TrainArgs(task="frozenlake-4x4", method="rl_f", init="dagger", dagger_beta0=0.5,
                       dagger_repeats="once").resolved().to_dict()
    settings = run_settings(dagger, 64)
    assert [settings[f"dagger_{k}"] for k in ("beta0", "alpha", "quota", "repeats")] == [0.5, 0.95, 100, "once"]
    bc = TrainArgs(task="frozenlake-4x4", method="cerl").resolved().to_dict()
    assert "dagger_beta0" not in run_settings(bc, 64)


def test_the_report_names_the_rl_phases_length_for_runs_with_one():
    from training.config import TrainArgs
    from training.diagnose import run_settings

    assert run_settings(TrainArgs(task="babyai-pickup", method="cerl", iterations=160).resolved().to_dict(), 64)["iterations"] == 160
    assert run_settings(TrainArgs(task="babyai-pickup", method="cerl").resolved().to_dict(), 64)["iterations"] == 80
    assert "iterations" not in run_settings(TrainArgs(task="babyai-pickup", method="bc").resolved().to_dict(), 64)


def test_the_report_names_the_options_a_run_turned_on_and_only_those():
    from training.config import TrainArgs
    from training.diagnose import run_settings

    default = run_settings(TrainArgs(task="babyai-pickup", method="cerl").resolved().to_dict(), 64)
    assert not {"bc_unvisited", "loop_labels", "revisit_penalty", "entropy_coef"} & default.keys()
    tuned = TrainArgs(task="babyai-pickup", method="cerl", bc_unvisited=0.2, loop_labels=300, revisit_penalty=0.1,
                      entropy_coef=0.01).resolved().to_dict()
    settings = run_settings(tuned, 64)
    assert (settings["bc_unvisited"], settings["loop_labels"], settings["revisit_penalty"], settings["entropy_coef"]) == \
        (0.2, 300, 0.1, 0.01)
