"""Own tasks in training: cerl-train --env / --oracle, cerl-label (VLM and imported labels), --frames."""

import json

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from tests.helpers import own_envs
from cerl_deploy.tasks import make_env
from cerl_deploy.tasks.recorded_frames import Frames
from cerl_deploy.tree import TreeSpec
from tests.helpers.fake_vlm_server import FakeVLMServer
from training.cli import main as train_main
from cerl_deploy.experts.base import ExpertAnswer
from training.experts import LabelingSession
from training.label import FRAME_KEYS, label_frames, read_frame_keys
from training.label import main as label_main
from training.label_store import LabelStore
from tests.helpers.trees import TREES

TINY = ["--image-size", "16", "--num-envs", "2", "--rollout-steps", "16", "--eval-episodes", "3", "--eval-interval", "1",
        "--sup-epochs", "2", "--precision", "fp32", "--quiet"]
CORRIDOR_TREE = {"type": "fallback", "name": "root", "children": [
    {"type": "sequence", "name": "go", "children": [
        {"type": "condition", "name": "right?", "function": own_envs.QUERY},
        {"type": "action", "name": "right", "function": "right"}]},
    {"type": "action", "name": "left", "function": "left"}]}


@pytest.fixture
def corridor_tree(tmp_path):
    path = tmp_path / "corridor.json"
    path.write_text(json.dumps(CORRIDOR_TREE))
    return str(path)


def test_cerl_train_on_an_own_env_with_an_oracle(tmp_path, corridor_tree):
    result = CliRunner().invoke(train_main, ["--env", "tests.helpers.own_envs:Corridor", "--oracle", "tests.helpers.own_envs:truth", "--tree", corridor_tree,
                                             "--method", "cerl", "--budget", "20", "--iterations", "1",
                                             "--out", str(tmp_path / "run"), *TINY])
    assert result.exit_code == 0, result.output
    assert "cerl on tests.helpers.own_envs:Corridor" in result.output and "decision accuracy" in result.output
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["task"] == "tests.helpers.own_envs:Corridor" and config["env"]["oracle"] == "tests.helpers.own_envs:truth"


def test_an_own_env_needs_its_tree_and_one_source(tmp_path):
    runner = CliRunner()
    no_tree = runner.invoke(train_main, ["--env", "tests.helpers.own_envs:Corridor", "--out", str(tmp_path / "a")])
    assert no_tree.exit_code == 2 and "an own env needs its tree (--tree T.json)" in no_tree.output
    both = runner.invoke(train_main, ["--env", "tests.helpers.own_envs:Corridor", "--task", "numberline", "--out", str(tmp_path / "b")])
    assert both.exit_code == 2 and "--task is the old name of --env: give --env once" in both.output


def test_an_oracle_that_breaks_keeps_the_labels_bought(tmp_path, corridor_tree):
    own_envs.COUNTED["calls"] = 0
    out = tmp_path / "run"
    result = CliRunner().invoke(train_main, ["--env", "tests.helpers.own_envs:Corridor", "--oracle", "tests.helpers.own_envs:fails_after_ten",
                                             "--tree", corridor_tree, "--method", "bc", "--budget", "50",
                                             "--out", str(out), *TINY])
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert "raised RuntimeError for the query 'Is the goal to the right?': sensor unplugged" in result.output
    assert "kept in" in result.output and "--resume" in result.output
    with LabelStore.open(out / "labels.sqlite") as store:
        assert 1 <= store.count() <= 10


# --- cerl-label ---------------------------------------------------------------------------------------
COURIER = TreeSpec.load(TREES.parent / "custom_task" / "tree.json")
EAST, WEST, NORTH, SOUTH = COURIER.vocabulary


class Scripted:
    """Answers from the frame's context text: the set of true queries, comma-separated names."""

    name = "scripted"

    def __init__(self):
        self.asked = []

    def answer(self, requests):
        self.asked += [(r.context, r.query) for r in requests]
        words = {EAST: "east", WEST: "west", NORTH: "north", SOUTH: "south"}
        return [ExpertAnswer(words[r.query] in r.context.split(",")) for r in requests]


def scripted_frames(texts):
    images = np.stack([np.full((8, 8, 3), i, np.uint8) for i in range(len(texts))])
    return Frames("mem", [f"{i}.png" for i in range(len(texts))], images, list(texts))


def test_frames_ask_what_the_tree_visits_given_the_experts_answers(tmp_path):
    frames = scripted_frames(["east", "west", "north", "south", ""])
    expert = Scripted()
    with LabelStore.open(tmp_path / "s.sqlite") as store:
        counts = label_frames(frames, COURIER, LabelingSession(expert, store, 100))
        assert counts["frames_labelled"] == 5 and not counts["stopped_by_budget"]
    asked = {}
    for context, query in expert.asked:
        asked.setdefault(context, []).append(query)
    assert asked == {"east": [EAST], "west": [EAST, WEST], "north": [EAST, WEST, NORTH],
                     "south": [EAST, WEST, NORTH, SOUTH], "": [EAST, WEST, NORTH, SOUTH]}


def test_queries_all_budget_and_never_paying_twice(tmp_path):
    frames = scripted_frames(["east", "west", "north"])
    with LabelStore.open(tmp_path / "s.sqlite") as store:
        first = Scripted()
        counts = label_frames(frames, COURIER, LabelingSession(first, store, 6), queries="all", parallel=2)
        assert store.count("scripted") == 6 and counts["stopped_by_budget"] and counts["frames_labelled"] == 1
        again = Scripted()
        label_frames(frames, COURIER, LabelingSession(again, store, 12), queries="all")
        assert len(again.asked) == 6 and store.count("scripted") == 12  # only the labels not in the store


def write_frozenlake_frames(folder, episodes=2):
    """Frames and context of expert episodes of FrozenLake 4x4 (as examples/record_frames.py writes them)."""
    from cerl_deploy.executor import Executor

    spec = TreeSpec.load(TREES / "frozenlake.json")
    env, executor = make_env("frozenlake-4x4", image_size=32), Executor(spec)
    folder.mkdir()
    rows, n = [], 0
    for episode in range(episodes):
        obs, info = env.reset(seed=episode)
        done = False
        while not done:
            Image.fromarray(obs).save(folder / f"{n:04d}.png")
            rows.append({"file": f"{n:04d}.png", "text": info["text"]})
            action = executor.tick(lambda q: env.answer(spec.vocabulary[q])).action
            obs, _, terminated, truncated, info = env.step(env.action_index(action))
            done, n = terminated or truncated, n + 1
    (folder / "frames.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return spec


def test_cerl_label_with_a_vlm_resumes_without_paying_twice(tmp_path):
    write_frozenlake_frames(tmp_path / "frames")
    tree = str(TREES / "frozenlake.json")
    with FakeVLMServer() as server:
        def label(budget):
            return CliRunner().invoke(label_main, [str(tmp_path / "frames"), "--tree", tree, "--expert", "vlm",
                                                   "--vlm-base-url", server.url, "--vlm-model", "oracle-echo",
                                                   "--budget", str(budget), "--image-size", "16", "--out", str(tmp_path / "lab")])
        first = label(6)
        assert first.exit_code == 0, first.output
        assert "6 labels bought now, 6 of 6 spent" in first.output and "expert cost" in first.output
        done = json.loads((tmp_path / "lab" / "label_report.json").read_text())["frames_labelled"]
        assert 0 < done < len(list((tmp_path / "frames").glob("*.png")))  # the budget stopped it part-way
        assert len(read_frame_keys(tmp_path / "lab" / FRAME_KEYS)) == done  # only the frames labelled are listed
        requests = len(server.exchanges)
        again = label(6)
        assert "0 labels bought now" in again.output and len(server.exchanges) == requests
        more = label(10)
        assert "4 labels bought now, 10 of 10 spent" in more.output
        assert all("FrozenLake-v1 on a 4x4 grid" in x.prompt for x in server.exchanges)  # the frame's context
    report = json.loads((tmp_path / "lab" / "label_report.json").read_text())
    assert report["labels_spent"] == 10 and report["expert_usage"]["answers"] == 10
    with LabelStore.open(tmp_path / "lab" / "labels.sqlite") as store:
        rows = list(store.iter_rows())
    spec = TreeSpec.load(tree)
    assert len(rows) == 10 and all(r.image.shape == (16, 16, 3) for r in rows)
    assert all(r.label == bool(r.label) and r.query in spec.vocabulary for r in rows)


def test_imported_labels_are_checked_before_any_is_stored(tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(3):
        Image.fromarray(np.full((10, 12, 3), 40 * i, np.uint8)).save(frames / f"{i}.png")
    tree = str(TREES.parent / "custom_task" / "tree.json")
    good = tmp_path / "labels.csv"
    good.write_text(f"frame,query,answer\n0.png,{EAST},yes\n1.png,{WEST},false\n")
    bad_frame = tmp_path / "bad_frame.csv"
    bad_frame.write_text(f"frame,query,answer\n0.png,{EAST},yes\n9.png,{EAST},no\n")
    bad_query = tmp_path / "bad_query.jsonl"
    bad_query.write_text(json.dumps({"frame": "0.png", "query": "Is it raining?", "answer": True}) + "\n")
    bad_answer = tmp_path / "bad_answer.csv"
    bad_answer.write_text(f"frame,query,answer\n0.png,{EAST},maybe\n")
    out = tmp_path / "lab"

    def run(labels):
        return CliRunner().invoke(label_main, [str(frames), "--tree", tree, "--labels", str(labels), "--out", str(out),
                                               "--image-size", "8"])
    for path, message in [(bad_frame, "bad_frame.csv:3: frame '9.png' is not in"),
                          (bad_query, "bad_query.jsonl:1: query 'Is it raining?' is not a condition of"),
                          (bad_answer, "bad_answer.csv:2: answer 'maybe' is not true/false")]:
        result = run(path)
        assert result.exit_code == 2 and message in result.output and "Traceback" not in result.output
    with LabelStore.open(out / "labels.sqlite") as store:
        assert store.count() == 0
    result = run(good)
    assert result.exit_code == 0 and "imported 2 labels" in result.output
    assert "imported 0 labels" in run(good).output  # importing again adds nothing
    undecodable = frames / "3.png"
    undecodable.write_bytes(b"junk")
    result = run(good)
    assert result.exit_code == 2 and "3.png: cannot decode the image" in result.output
    with LabelStore.open(out / "labels.sqlite") as store:
        assert store.count() == 2  # nothing bought or imported is lost


def test_cerl_train_on_frames(tmp_path):
    write_frozenlake_frames(tmp_path / "frames", episodes=3)
    tree = str(TREES / "frozenlake.json")
    with FakeVLMServer() as server:
        result = CliRunner().invoke(label_main, [str(tmp_path / "frames"), "--tree", tree, "--expert", "vlm",
                                                 "--vlm-base-url", server.url, "--vlm-model", "oracle-echo", "--budget", "40",
                                                 "--queries", "all", "--image-size", "16", "--out", str(tmp_path / "lab")])
        assert result.exit_code == 0, result.output
    runner = CliRunner()
    result = runner.invoke(train_main, ["--frames", str(tmp_path / "lab"), "--tree", tree, "--method", "bc",
                                        "--sup-epochs", "2", "--precision", "fp32", "--quiet", "--out", str(tmp_path / "run")])
    assert result.exit_code == 0, result.output
    assert "held-out accuracy" in result.output
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    assert report["labels"] == 40 and sum(report["split"]) == 40 and report["split"][1:] == [4, 4]
    assert sum(report["test_pairs_per_query"].values()) == 4
    assert set(report["test_accuracy_per_query"]) == set(TreeSpec.load(tree).vocabulary)
    for method in ("cerl", "rl_f", "dagger"):
        refused = runner.invoke(train_main, ["--frames", str(tmp_path / "lab"), "--tree", tree, "--method", method,
                                             "--out", str(tmp_path / method)])
        assert refused.exit_code == 2 and "--frames trains --method bc only" in refused.output
        assert "needs an env" in refused.output or "only an env can produce" in refused.output
