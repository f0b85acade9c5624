"""NaN probabilities are an error by default (they used to read as False without a word), or read as
the answer ``nan_policy`` names, counted; only visited conditions matter, in every mode."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from cerl_deploy.cli.run import main as run_main
from cerl_deploy.condition_model import ConditionModel
from cerl_deploy.errors import CerlError
from cerl_deploy.runtime import NaNProbability, Runtime
from cerl_deploy.tree import TreeSpec
from tests.helpers.trees import TREES
from tests.helpers.toy_onnx import toy_model, write_toy_model

SIDE = 16
TREE = TreeSpec.from_json(json.dumps({"type": "selector", "name": "Root", "children": [
    {"type": "sequence", "name": "SA", "children": [{"type": "condition", "name": "A", "function": "a?"},
                                                   {"type": "action", "name": "X", "function": "X"}]},
    {"type": "sequence", "name": "SB", "children": [{"type": "condition", "name": "B", "function": "b?"},
                                                   {"type": "action", "name": "Y", "function": "Y"}]},
    {"type": "action", "name": "Z", "function": "Z"}]}))
CONFIGS = [dict(mode="fused"), dict(mode="fused", cache=False), dict(mode="fused", profile_nodes=True),
           dict(mode="lazy"), dict(mode="lazy", profile_nodes=True)]
IMAGES = np.random.default_rng(0).integers(0, 256, (4, SIDE, SIDE, 3), dtype=np.uint8)


def runtime(biases, **kwargs) -> Runtime:
    """A runtime whose p(true) per query is sigmoid(bias) (NaN for a NaN bias), whatever the image."""
    w = np.zeros((3, len(biases)), np.float32)
    model = ConditionModel.load(toy_model(["a?", "b?"], SIDE, weights=(w, np.array(biases, np.float32)))
                                .SerializeToString())
    return Runtime(TREE, model, **kwargs)


@pytest.mark.parametrize("config", CONFIGS)
def test_a_visited_nan_raises_by_default(config):
    rt = runtime([np.nan, 5.0], **config)
    for call in (lambda: rt.step(IMAGES[0]), lambda: rt.step_batch(IMAGES), lambda: rt.act_batch(IMAGES),
                 lambda: rt.act(IMAGES[1])):
        with pytest.raises(NaNProbability, match=r"gave p\(true\) = NaN for 'a\?'") as exc:
            call()
        assert "\n" not in str(exc.value)


@pytest.mark.parametrize("config", CONFIGS)
@pytest.mark.parametrize("policy, same_as", [("false", -20.0), ("true", 20.0)])
def test_the_policy_reads_nan_as_its_answer_and_counts(config, policy, same_as):
    rt = runtime([np.nan, np.nan], nan_policy=policy, **config)
    reference = runtime([same_as, same_as], **config)
    assert [rt.act(i) for i in IMAGES] == [reference.act(i) for i in IMAGES] == ["Z" if policy == "false" else "X"] * 4
    assert rt.nan_ticks == 4
    assert rt.act_batch(IMAGES) == reference.act_batch(IMAGES)
    assert [d.action for d in rt.step_batch(IMAGES)] == [d.action for d in reference.step_batch(IMAGES)]
    assert rt.nan_ticks == 12 and rt.fork().nan_policy == policy


@pytest.mark.parametrize("config", CONFIGS)
def test_a_nan_in_a_query_the_tick_does_not_visit_changes_nothing(config):
    rt = runtime([20.0, np.nan], **config)  # a? is true: b? is never visited
    assert rt.act(IMAGES[0]) == "X" and rt.act_batch(IMAGES) == ["X"] * 4 and rt.nan_ticks == 0


def test_an_unknown_policy_is_refused():
    with pytest.raises(CerlError, match="unknown nan_policy 'maybe'"):
        runtime([0.0, 0.0], nan_policy="maybe")


def test_cerl_run_stops_on_nan_by_default_and_counts_with_a_policy(tmp_path):
    spec = TreeSpec.load(TREES / "numberline.json")
    v = len(spec.vocabulary)
    model = write_toy_model(tmp_path / "m.onnx", spec.vocabulary, 32, task="numberline", tree_sha256=spec.sha256,
                            weights=(np.zeros((3, v), np.float32), np.full(v, np.nan, np.float32)))
    args = ["--tree", str(TREES / "numberline.json"), "--model", str(model), "--episodes", "1"]
    failed = CliRunner().invoke(run_main, args)
    assert failed.exit_code == 2 and failed.output.count("\n") == 1 and "= NaN for" in failed.output
    ok = CliRunner().invoke(run_main, [*args, "--nan-policy", "false", "--json", str(tmp_path / "r.json")])
    assert ok.exit_code == 0, ok.output
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["nan_policy"] == "false" and report["nan_ticks"] > 0
    assert f"note: in {report['nan_ticks']} ticks the model gave NaN" in ok.output
