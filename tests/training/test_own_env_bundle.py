"""An own env's options travel with the model: checkpoint ``env`` -> bundle ``env.json`` -> ``cerl-run --bundle``.

The acceptance road of issue 18 (``cerl-train --env mod:Env --oracle mod:truth``, ``cerl-export``,
``cerl-run --bundle`` with nothing repeated), with tiny settings, and what a recorded entry point
may name (only a module of the working folder or PYTHONPATH is used).
"""

import json

import pytest
from click.testing import CliRunner

from cerl_deploy.bundle import read_bundle
from cerl_deploy.cli.bench import main as bench_main
from cerl_deploy.cli.run import main as run_main
from cerl_deploy.errors import CerlError
from cerl_deploy.tasks.env_spec import EnvSpec, recorded_spec, resolve_env, spec_of
from exporters.cli import main as export_main
from tests.training.test_own_task import CORRIDOR_TREE
from training.checkpoint import Checkpoint
from training.cli import main as train_main

ENV = ["--env", "tests.helpers.own_envs:Corridor", "--env-kwargs", '{"obs": "dict", "length": 5}', "--obs-key", "frame",
       "--oracle", "tests.helpers.own_envs:truth", "--max-steps", "12"]
RECORD = {"env": "tests.helpers.own_envs:Corridor", "env_kwargs": {"obs": "dict", "length": 5}, "obs_key": "frame",
          "image_from": "obs", "action_map": None, "success_key": "success", "oracle": "tests.helpers.own_envs:truth",
          "max_steps": 12}
TINY = ["--image-size", "16", "--num-envs", "2", "--rollout-steps", "16", "--eval-episodes", "3", "--eval-interval", "1",
        "--sup-epochs", "2", "--precision", "fp32", "--quiet"]


def invoke(command, args, code=0):
    result = CliRunner().invoke(command, args)
    assert result.exit_code == code, result.output
    return result.output


def test_train_export_and_run_the_bundle_without_env_options(tmp_path):
    tree = tmp_path / "t.json"
    tree.write_text(json.dumps(CORRIDOR_TREE))
    run = tmp_path / "run"
    out = invoke(train_main, [*ENV, "--tree", str(tree), "--method", "cerl", "--budget", "20", "--iterations", "1",
                              "--out", str(run), *TINY])
    assert "decision accuracy" in out
    assert Checkpoint.load(run / "model.pt").env == RECORD  # recorded at training time
    # --no-label-store: the parity observations are rollouts of the env the checkpoint recorded
    out = invoke(export_main, [str(run / "model.pt"), "--no-label-store", "--bundle", str(run / "c.cerl"),
                               "--parity-samples", "8", "--probe-samples", "4", "--bench-repeats", "0"])
    assert "rollouts of tests.helpers.own_envs:Corridor" in out and "env.json" in out
    bundle = read_bundle(run / "c.cerl")
    assert bundle.env == RECORD and "env.json" in bundle.manifest["members"]

    out = invoke(run_main, ["--bundle", str(run / "c.cerl"), "--episodes", "3", "--json", str(tmp_path / "r.json")])
    assert "success rate" in out and "decision accuracy" in out
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["env"] == "tests.helpers.own_envs:Corridor" and report["decision_accuracy"] is not None
    assert spec_of("tests.helpers.own_envs:Corridor") == EnvSpec(**RECORD)

    # an option given on the command line overrides the recorded one (here: observations without an image)
    out = invoke(run_main, ["--bundle", str(run / "c.cerl"), "--env-kwargs", '{"obs": "vector"}', "--episodes", "1"], 2)
    assert "--obs-key 'frame' needs a Dict observation" in out and "Traceback" not in out
    # cerl-bench takes the recorded env as well, and an own env by name with its options
    out = invoke(bench_main, ["--bundle", str(run / "c.cerl"), "--frames", "8", "--rounds", "1", "--round-time", "0.01",
                              "--no-cold-start", "--batch-sizes", "1"])
    assert "frames of tests.helpers.own_envs:Corridor oracle rollouts" in out
    out = invoke(bench_main, ["--bundle", str(run / "c.cerl"), *ENV[:6], "--oracle", "tests.helpers.own_envs:truth",
                              "--frames", "8", "--rounds", "1", "--round-time", "0.01", "--no-cold-start",
                              "--batch-sizes", "1"])
    assert "frames of tests.helpers.own_envs:Corridor oracle rollouts" in out


@pytest.mark.parametrize("record, message", [
    ({"env": "os:system", "env_kwargs": {"command": "true"}}, "module 'os' is not in the working folder or on PYTHONPATH"),
    ({"env": "tests.helpers.own_envs:Corridor", "oracle": "subprocess:run"}, "\\$.oracle: 'subprocess:run'"),
    ({"env": "no_such_module_here:Env"}, "module 'no_such_module_here' is not importable here"),
    ({"env": 3}, "\\$.env: expected a string"),
    ({"env": "a:B", "env_kwargs": []}, "\\$.env_kwargs: expected an object"),
    ({"env": "a:B", "action_map": {"left": "0"}}, "\\$.action_map: expected label: integer action pairs"),
    ({"env": "a:B", "shell": True}, "\\$.shell: unknown env option"),
    ([1], "expected an object of env options"),
])
def test_a_recorded_env_names_only_local_code_and_plain_options(record, message):
    with pytest.raises(CerlError, match=message):
        recorded_spec(record, "b.cerl: env.json")


def test_recorded_options_are_the_defaults_and_another_env_ignores_them():
    recorded = recorded_spec(RECORD, "b.cerl: env.json")
    assert recorded == EnvSpec(**RECORD)
    assert recorded_spec(RECORD, "b.cerl: env.json", explicit="other:Env") is None
    assert recorded_spec(None, "b.cerl: env.json") is None
    name = resolve_env(RECORD["env"], {"max_steps": 3}, recorded)
    assert spec_of(name).max_steps == 3 and spec_of(name).obs_key == "frame" and spec_of(name).env_kwargs["length"] == 5
    assert resolve_env("frozenlake-4x4", {}, recorded) == "frozenlake-4x4"  # a built-in name takes no record
