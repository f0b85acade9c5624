"""The recorded-frames road against BC in the env, paired: the same expert episodes give the same
BC rows and, from them, the same model (issue 18's comparison without seed noise)."""

from __future__ import annotations

import json

import numpy as np
import torch
from click.testing import CliRunner

from cerl_deploy.tasks.episodes import EVAL_SEED_BASE, training_episode_seeds
from cerl_deploy.tree import TreeSpec
from examples.record_frames import main as record_main
from tests.helpers.fake_vlm_server import FakeVLMServer
from tests.helpers.trees import TREES
from training.checkpoint import Checkpoint
from training.cli import main as train_main
from training.frames import load_labelled
from training.label import FRAME_KEYS, read_frame_keys
from training.label import main as label_main

SMALL = ["--image-size", "16", "--sup-epochs", "2", "--precision", "fp32", "--threads", "1", "--quiet"]


def test_training_episode_seeds_are_a_fixed_stream_below_the_evaluation_seeds():
    first = [s for s, _ in zip(training_episode_seeds(3), range(50))]
    assert first == [s for s, _ in zip(training_episode_seeds(3), range(50))]
    assert first != [s for s, _ in zip(training_episode_seeds(4), range(50))]
    assert all(0 <= s < EVAL_SEED_BASE for s in first)


def test_frames_of_the_env_runs_episodes_give_its_rows_and_its_model(tmp_path):
    tree = str(TREES / "frozenlake.json")
    runner = CliRunner()
    env_run = tmp_path / "env"
    result = runner.invoke(train_main, ["--env", "frozenlake-4x4", "--method", "bc", "--budget", "60", "--seed", "1",
                                        "--eval-episodes", "2", *SMALL, "--out", str(env_run)])
    assert result.exit_code == 0, result.output
    rows = [json.loads(line) for line in (env_run / "metrics.jsonl").read_text().splitlines()]
    kept = next(r["collect_successful_episodes"] for r in rows if "collect_successful_episodes" in r)
    assert kept >= 2

    frames = tmp_path / "frames"
    result = runner.invoke(record_main, ["--env", "frozenlake-4x4", "--tree", tree, "--episodes", str(kept),
                                         "--bc-seed", "1", "--successful-only", "--image-size", "16", "--out", str(frames)])
    assert result.exit_code == 0, result.output
    with FakeVLMServer() as server:
        result = runner.invoke(label_main, [str(frames), "--tree", tree, "--expert", "vlm", "--vlm-base-url", server.url,
                                            "--vlm-model", "oracle-echo", "--budget", "60", "--image-size", "16",
                                            "--quiet", "--out", str(tmp_path / "lab")])
        assert result.exit_code == 0, result.output
    entries = read_frame_keys(tmp_path / "lab" / FRAME_KEYS)
    assert [f for f, _ in entries] == sorted(p.name for p in frames.glob("*.png"))

    pairs, labels = load_labelled(tmp_path / "lab", TreeSpec.load(tree))
    with np.load(env_run / "dsup.npz") as env_pairs:
        np.testing.assert_array_equal(pairs.images, env_pairs["images"])
        np.testing.assert_array_equal(pairs.query_ids, env_pairs["query_ids"])
        np.testing.assert_array_equal(pairs.labels, env_pairs["labels"])
    assert labels <= len(pairs)  # a state seen twice is two rows, one label

    frames_run = tmp_path / "frames_run"
    result = runner.invoke(train_main, ["--frames", str(tmp_path / "lab"), "--tree", tree, "--method", "bc", "--seed", "1",
                                        *SMALL, "--out", str(frames_run)])
    assert result.exit_code == 0, result.output
    report = json.loads((frames_run / "report.json").read_text())
    assert report["labels"] == labels and report["rows"] == len(pairs) == sum(report["split"])
    env_weights = Checkpoint.load(env_run / "model.pt").model.state_dict()
    frames_weights = Checkpoint.load(frames_run / "model.pt").model.state_dict()
    assert env_weights.keys() == frames_weights.keys()
    assert all(torch.equal(env_weights[k], frames_weights[k]) for k in env_weights)


def test_frame_keys_list_the_labelled_frames_and_weigh_repeated_ones(tmp_path):
    from PIL import Image

    frames = tmp_path / "frames"
    frames.mkdir()
    tree = str(TREES.parent / "custom_task" / "tree.json")
    spec = TreeSpec.load(tree)
    query = spec.vocabulary[0]
    # c shows a's image again; d shows b's image but no label names it
    for name, value in [("a.png", 10), ("b.png", 200), ("c.png", 10), ("d.png", 200)]:
        Image.fromarray(np.full((8, 8, 3), value, np.uint8)).save(frames / name)
    labels = tmp_path / "labels.csv"
    labels.write_text(f"frame,query,answer\na.png,{query},yes\nb.png,{query},no\nc.png,{query},yes\n")
    out = tmp_path / "lab"
    for _ in range(2):  # a rerun lists no frame twice
        result = CliRunner().invoke(label_main, [str(frames), "--tree", tree, "--labels", str(labels), "--image-size", "8",
                                                 "--out", str(out)])
        assert result.exit_code == 0, result.output
    assert [f for f, _ in read_frame_keys(out / FRAME_KEYS)] == ["a.png", "b.png", "c.png"]
    pairs, n_labels = load_labelled(out, spec)
    assert n_labels == 2 and len(pairs) == 3  # c's label is a's, stored once, trained on twice
    assert pairs.labels.tolist() == [True, False, True] and (pairs.images[:, 0, 0, 0] == [10, 200, 10]).all()

    refused = tmp_path / "refused.csv"  # a file refused on its last row lists none of its frames
    refused.write_text(f"frame,query,answer\nd.png,{query},no\nd.png,Is it raining?,no\n")
    result = CliRunner().invoke(label_main, [str(frames), "--tree", tree, "--labels", str(refused), "--image-size", "8",
                                             "--out", str(out)])
    assert result.exit_code == 2 and "refused.csv:3" in result.output
    assert [f for f, _ in read_frame_keys(out / FRAME_KEYS)] == ["a.png", "b.png", "c.png"]

    for content, message in [(b'{"file": "a.png"}\n', "frame_keys.jsonl:1: expected"),
                             (b"\xff\xfe\n", "frame_keys.jsonl: not UTF-8 text")]:
        (out / FRAME_KEYS).write_bytes(content)
        result = CliRunner().invoke(train_main, ["--frames", str(out), "--tree", tree, "--method", "bc", "--quiet",
                                                 "--out", str(tmp_path / "run")])
        assert result.exit_code == 2 and message in result.output and "Traceback" not in result.output
