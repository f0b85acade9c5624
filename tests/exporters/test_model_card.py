"""The model card: built from a checkpoint and the run folder training writes, rendered, printed by the CLIs."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest
from click.testing import CliRunner
from tests.helpers.export_fixtures import checkpoint_file, make_checkpoint, shared_export  # noqa: F401  (fixture)

from cerl_deploy.bundle import read_bundle, write_bundle
from cerl_deploy.cli import write_json
from cerl_deploy.model_card import render_markdown
from cerl_deploy.stats import wilson_interval


def write_run_folder(folder, ck, **overrides):
    """What cerl-train leaves beside model.pt, written with training's own functions."""
    from training.config import TrainArgs
    from training.evaluate import EvalResult
    from training.run_files import MetricsLog
    from training.train import _final_report, run_config

    cfg = TrainArgs(task=ck.task, method="cerl", budget=30, seed=3, image_size=ck.model.config.image_size,
                    iterations=2, **overrides).resolved()
    write_json(folder / "config.json", run_config(cfg, ck.tree))
    log = MetricsLog(folder / "metrics.jsonl", start=0.0)
    log.write(phase="bc", labels_spent=30, collect_episodes=9, collect_successful_episodes=4, pairs_kept=48,
              stopped_idle=False)
    for epoch in (1, 2, 3):
        log.write(phase="bc", epoch=epoch, **{"sup/val_loss": 0.5 / epoch, "sup/val_accuracy": 0.6 + 0.1 * epoch})
    log.write(phase="bc", bc_best_epoch=3, bc_epochs_run=3, bc_val_accuracy=0.9, bc_test_accuracy=0.8, bc_split=[40, 4, 5])
    for iteration in (1, 2):
        log.write(phase="rl", iteration=iteration, env_steps=1024 * iteration, labels_spent=30)
    result = EvalResult(episodes=100, success_rate=0.97, decision_accuracy=0.99, distinct_decision_accuracy=0.98,
                        mean_return=0.97, mean_length=6.5, inference_s_per_episode=0.002)
    log.write(phase="final", labels_spent=30, **result.metrics())
    log.close()
    report = _final_report(cfg, ck.model, result, SimpleNamespace(spent=30))
    write_json(folder / "report.json", report)
    return report


def test_the_card_holds_what_the_run_folder_says(tmp_path):
    from exporters.onnx_export import build_metadata
    from training.model import parameter_count

    ck = make_checkpoint()
    report = write_run_folder(tmp_path, ck)
    from exporters.model_card import build_card

    card, notes = build_card(ck, tmp_path / "model.pt", precision="int8", int8_agreement=0.995)
    assert notes == []
    assert card["task"] == "frozenlake-4x4" and card["tree"]["sha256"] == ck.tree.sha256
    assert card["tree"]["actions"] == list(ck.tree.actions) and card["tree"]["queries"] == len(ck.tree.vocabulary)
    assert {k: card["method"][k] for k in ("name", "resolved", "init", "er_coef", "profile", "seed")} == \
        {"name": "cerl", "resolved": "rl_f", "init": "bc", "er_coef": 0.1, "profile": "cpu", "seed": 3}
    assert card["method"]["options"]["iterations"] == 2 and card["method"]["options"]["supervised.patience"] == 30
    assert not any(k.startswith("dagger.") for k in card["method"]["options"])  # a CERL run fits no DAgger
    assert card["expert"] == {"kind": "oracle", "noise": 0.0, "noise_per_query": {}, "vlm_model": None,
                              "labels_bought": 30, "budget": 30, "usage": None}
    assert card["training"] == {
        "bc": {"epochs_run": 3, "best_epoch": 3, "split": [40, 4, 5], "val_accuracy": 0.9, "test_accuracy": 0.8,
               "test_accuracy_interval_95": list(wilson_interval(4, 5))},
        "rl": {"iterations": 2, "env_steps": 2048}}
    evaluation = card["evaluation"]
    assert evaluation["episodes"] == 100 and evaluation["success_rate"] == 0.97
    assert evaluation["success_interval_95"] == list(wilson_interval(97, 100))
    assert evaluation["decision_accuracy"] == 0.99 and evaluation["seed_base"] == 1_000_000
    assert card["deployed_model"] == {"precision": "int8", "int8_agreement_vs_fp32": 0.995}
    assert card["input"]["image_size"] == 32 and "does not resize" in card["input"]["resize_policy"]
    # one definition: the ONNX metadata's count; report.json's adds the critic
    deployed = int(build_metadata(ck)["cerl.parameter_count"])
    assert card["parameters"]["deployed"] == deployed == report["deployed_parameter_count"]
    assert card["parameters"]["critic_training_only"] == report["parameter_count"] - deployed == 64 * 64 + 64 + 64 + 1
    assert report["parameter_count"] == parameter_count(ck.model) and card["parameters"]["image_encoder"] == "table3"
    assert card["license"] == "MIT" and "frozenlake-4x4" in card["intended_use"]
    assert card["sources"] == ["model.pt", "config.json", "metrics.jsonl", "report.json"]
    json.dumps(card, allow_nan=False)  # plain JSON

    text = render_markdown(card)
    for needle in ("# Model card: frozenlake-4x4", "**Labels bought**: 30 of a budget of 30",
                   "success rate 97.0% (95% CI 91.5-99.0%)", "decision accuracy 99.0%", "test accuracy 80.0% (95% CI",
                   "**Parameters**: " + f"{deployed:,} deployed (the critic's 4,225", "**License**: MIT",
                   "int8 decisions agree with fp32 on 99.5%", "cerl (resolved rl_f, init bc",
                   "**Image encoder**: table3 (the paper's Table 3)"):
        assert needle in text, needle


def test_a_checkpoint_alone_or_in_a_foreign_folder_gets_a_card_from_itself(tmp_path):
    from exporters.model_card import build_card

    ck = make_checkpoint()
    card, notes = build_card(ck, tmp_path / "model.pt", precision="fp32")
    assert notes == [] and card["evaluation"] is None and card["sources"] == ["model.pt"]
    assert card["method"]["name"] == "untrained" and card["expert"]["labels_bought"] is None
    assert "- **Evaluation**: not recorded" in render_markdown(card)
    write_run_folder(tmp_path, ck)
    config = json.loads((tmp_path / "config.json").read_text())
    (tmp_path / "config.json").write_text(json.dumps({**config, "tree_sha256": "0" * 64}))
    card, notes = build_card(ck, tmp_path / "model.pt", precision="fp32")
    assert card["evaluation"] is None and len(notes) == 1 and "belongs to another run" in notes[0]
    (tmp_path / "config.json").write_text(json.dumps(config))
    (tmp_path / "report.json").write_text("{broken")
    card, notes = build_card(ck, tmp_path / "model.pt", precision="fp32")
    assert "report.json: not valid JSON" in notes[0] and card["training"]["rl"]["iterations"] == 2


@pytest.mark.parametrize("card", [{}, {"card_version": 1, "task": ["x"], "tree": "y", "method": {"options": [1]},
                                       "evaluation": {"success_rate": "high"}, "parameters": {"deployed": True},
                                       "license": "\x1b[31mred\x1b[0m" + "x" * 500}])
def test_rendering_a_strange_card_never_fails_and_prints_no_control_characters(card):
    text = render_markdown(card)
    assert "not recorded" in text and "\x1b" not in text
    assert all(len(line) < 700 for line in text.splitlines())


@pytest.fixture(scope="module")
def carded_bundle(tmp_path_factory):
    from exporters.model_card import build_card

    ck, onnx_path = shared_export(tmp_path_factory)
    folder = tmp_path_factory.mktemp("carded")
    write_run_folder(folder, ck)
    card, _ = build_card(ck, folder / "model.pt", precision="fp32")
    path = folder / "b.cerl"
    write_bundle(path, tree_json=ck.tree.canonical_json(), vocabulary=list(ck.vocabulary),
                 model_onnx=onnx_path.read_bytes(), info={"precision": "fp32"}, card=card)
    return path


def test_verify_bundle_and_cerl_run_info_print_the_card(carded_bundle, tmp_path):
    from cerl_deploy.cli.run import main as run_main
    from exporters.cli import main as export_main

    verify = CliRunner().invoke(export_main, ["--verify-bundle", str(carded_bundle)])
    assert verify.exit_code == 0, verify.output
    info = CliRunner().invoke(run_main, ["--bundle", str(carded_bundle), "--info"])
    assert info.exit_code == 0, info.output
    card = render_markdown(read_bundle(carded_bundle).card)
    assert card in verify.output and info.output.strip() == card  # the card alone: nothing ran
    assert "success rate 97.0%" in info.output and "Labels bought**: 30" in info.output
    plain = tmp_path / "plain.cerl"
    b = read_bundle(carded_bundle)
    write_bundle(plain, tree_json=b.tree_json, vocabulary=b.vocabulary, model_onnx=b.model_onnx)
    info = CliRunner().invoke(run_main, ["--bundle", str(plain), "--info"])
    assert info.exit_code == 0 and info.output.strip() == "model card: none in this bundle"
    missing = CliRunner().invoke(run_main, ["--info"])
    assert missing.exit_code == 2 and "--info prints a bundle's model card" in missing.output


@pytest.mark.slow
def test_a_trained_and_exported_bundle_carries_its_evaluation_and_labels(tmp_path):
    from exporters.cli import main as export_main
    from training.cli import main as train_main

    out = tmp_path / "run"
    result = CliRunner().invoke(train_main, ["--out", str(out), "--env", "numberline", "--method", "cerl", "--budget", "30",
                                             "--iterations", "2", "--image-size", "16", "--num-envs", "2",
                                             "--rollout-steps", "16", "--eval-episodes", "5", "--sup-epochs", "2",
                                             "--precision", "fp32", "--quiet", "--no-tensorboard"])
    assert result.exit_code == 0, result.output
    result = CliRunner().invoke(export_main, [str(out / "model.pt"), "--bundle", str(out / "m.cerl"),
                                              "--parity-samples", "8", "--bench-repeats", "0"])
    assert result.exit_code == 0, result.output
    assert "card.json" in result.output
    report = json.loads((out / "report.json").read_text())
    card = read_bundle(out / "m.cerl").card
    assert card["evaluation"]["success_rate"] == report["success_rate"] and card["evaluation"]["episodes"] == 5
    assert card["expert"]["labels_bought"] == report["labels_spent"] and card["method"]["name"] == "cerl"
    assert card["training"]["rl"] == {"iterations": 2, "env_steps": 32} and card["training"]["bc"]["epochs_run"] <= 2
    assert card["parameters"]["deployed"] == report["deployed_parameter_count"]
    assert card["sources"] == ["model.pt", "config.json", "metrics.jsonl", "report.json"]
