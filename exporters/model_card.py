"""Building a bundle's model card from a checkpoint and the run folder beside it.

What training writes (:mod:`training.train`): the checkpoint carries the final report as its
metrics; the run folder adds ``config.json`` (every resolved setting), ``report.json``,
``metrics.jsonl`` (the BC fit's row, the PPO iterations) and, for a VLM expert,
``expert_usage.json``. The folder is used only when its ``config.json`` names the checkpoint's
tree (the same sha256) and task: a checkpoint copied elsewhere gets a card from itself alone.
A file there that does not parse is a note, not a failure (the export does not need it).
The card's fields: :mod:`cerl_deploy.model_card`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from cerl_deploy.tasks.episodes import EVAL_SEED_BASE
from cerl_deploy.errors import CerlError
from cerl_deploy.model_card import (CARD_VERSION, GRAPH_RESIZE_POLICY, LICENSE, OUT_OF_SCOPE, PARAMETER_DEFINITION, RESIZE_POLICY,
                                    intended_use)
from cerl_deploy.stats import wilson_interval
from training.model import deployed_parameter_count, parameter_count
from training.run_files import read_json, read_metrics

# The settings of config.json that shaped the model, shown as the method's options, by the
# phase that reads them (a BC run's card does not list the PPO settings it never used).
_OPTIONS = {"all": ("budget", "image_size", "eval_episodes", "precision"),
            "rl": ("iterations", "rollout_steps", "num_envs", "lr", "normalize_rewards")}
_NESTED_OPTIONS = {"ppo": ("rl", ("epochs", "minibatch_size", "num_minibatches", "clip", "entropy_coef", "value_loss",
                                  "target_kl")),
                   "supervised": ("fit", ("batch_size", "epochs", "patience", "lr", "select")),
                   "dagger": ("dagger", ("quota", "beta0", "alpha"))}


def build_card(ck, checkpoint_path: Path, *, precision: str, int8_agreement: float | None = None,
               input_hw: tuple[int, int] | None = None) -> tuple[dict, list[str]]:
    """(card, notes) for the model of ``ck`` (a :class:`training.checkpoint.Checkpoint`) as bundled;
    ``input_hw``: the camera size of a graph that resizes itself (``cerl-export --input-size``)."""
    run, notes = _run_folder(ck, checkpoint_path.parent)
    config, report, rows = run.get("config", {}), run.get("report") or ck.metrics, run.get("metrics", [])
    size = ck.model.config.image_size
    deployed = deployed_parameter_count(ck.model)
    method = config.get("requested_method") or report.get("method") or ck.method
    card = {
        "card_version": CARD_VERSION,
        "task": ck.task,
        "tree": {"sha256": ck.tree.sha256, "queries": len(ck.tree.vocabulary), "actions": list(ck.tree.actions)},
        "method": _method(method, config, report),
        "expert": _expert(config, report, run.get("expert_usage")),
        "training": _training(rows),
        "evaluation": _evaluation(report),
        "deployed_model": {"precision": precision,
                           **({"int8_agreement_vs_fp32": int8_agreement} if int8_agreement is not None else {})},
        "input": _input(size, input_hw),
        "parameters": {"deployed": deployed, "critic_training_only": parameter_count(ck.model) - deployed,
                       "image_encoder": ck.model.config.image_encoder, "definition": PARAMETER_DEFINITION},
        "license": LICENSE,
        "intended_use": intended_use(ck.task, size),
        "out_of_scope": OUT_OF_SCOPE,
        "sources": [checkpoint_path.name, *sorted(run.get("sources", []))],
    }
    return _plain(card), notes


def _input(size: int, input_hw: tuple[int, int] | None) -> dict:
    if input_hw is None:
        return {"image_size": size, "shape": f"uint8 RGB [batch, {size}, {size}, 3]",
                "resize_policy": RESIZE_POLICY.format(n=size)}
    h, w = input_hw
    return {"image_size": size, "shape": f"uint8 RGB [batch, {h}, {w}, 3]",
            "resize_policy": GRAPH_RESIZE_POLICY.format(h=h, w=w, n=size)}


def _run_folder(ck, folder: Path) -> tuple[dict, list[str]]:
    """The run folder's files, when ``config.json`` there belongs to this checkpoint."""
    notes: list[str] = []
    config_path = folder / "config.json"
    if not config_path.is_file():
        return {}, notes
    run: dict[str, Any] = {"sources": []}
    try:
        config = read_json(config_path)
    except CerlError as exc:
        return {}, [f"model card: {exc}; the card is built from the checkpoint alone"]
    if not isinstance(config, dict) or config.get("tree_sha256") != ck.tree.sha256 or config.get("task") != ck.task:
        return {}, [f"model card: {config_path} belongs to another run (tree or task differ); "
                    "the card is built from the checkpoint alone"]
    run["config"], run["sources"] = config, ["config.json"]
    for name, key, reader in (("report.json", "report", read_json), ("metrics.jsonl", "metrics", read_metrics),
                              ("expert_usage.json", "expert_usage", read_json)):
        path = folder / name
        if not path.is_file():
            continue
        try:
            run[key] = reader(path)
            run["sources"].append(name)
        except CerlError as exc:
            notes.append(f"model card: {exc}; left out")
    if not isinstance(run.get("report"), dict):
        run.pop("report", None)
    return run, notes


def _method(name: str, config: dict, report: dict) -> dict:
    source = config or report
    method = {"name": name or None, "resolved": config.get("method"), "init": source.get("init"),
              "er_coef": source.get("er_coef"), "profile": source.get("profile"), "seed": source.get("seed")}
    resolved, init = config.get("method"), config.get("init")
    phases = {"all", *(["rl"] if resolved in ("rl_f", "rl_b") else []),
              *(["fit"] if resolved in ("bc", "dagger") or init in ("bc", "dagger") else []),
              *(["dagger"] if "dagger" in (resolved, init) else [])}
    options = {key: config[key] for phase in sorted(phases & set(_OPTIONS)) for key in _OPTIONS[phase] if key in config}
    for group, (phase, keys) in _NESTED_OPTIONS.items():
        if phase in phases and isinstance(config.get(group), dict):
            options.update({f"{group}.{k}": config[group][k] for k in keys if k in config[group]})
    return {**method, "options": {k: v for k, v in options.items() if v is not None}}


def _expert(config: dict, report: dict, usage: Any) -> dict:
    vlm = config.get("vlm") if isinstance(config.get("vlm"), dict) else {}
    per_query = config.get("expert_noise_query") or []
    return {"kind": config.get("expert") or report.get("expert") or ("oracle" if config else None),
            "noise": config.get("expert_noise"),
            "noise_per_query": {str(q): r for q, r in per_query} if isinstance(per_query, list) else {},
            "vlm_model": vlm.get("model"),
            "labels_bought": report.get("labels_spent"), "budget": config.get("budget"),
            "usage": usage if isinstance(usage, dict) else report.get("expert_usage")}


def _training(rows: list[dict]) -> dict:
    training: dict[str, Any] = {}
    fit = [r for r in rows if r.get("phase") == "bc" and "bc_best_epoch" in r]
    if fit:
        row = fit[-1]
        split = row.get("bc_split") or [0, 0, 0]
        bc = {"epochs_run": row.get("bc_epochs_run"), "best_epoch": row.get("bc_best_epoch"), "split": split,
              "val_accuracy": row.get("bc_val_accuracy"), "test_accuracy": row.get("bc_test_accuracy")}
        if split[2] and _finite(bc["test_accuracy"]):
            bc["test_accuracy_interval_95"] = list(wilson_interval(round(bc["test_accuracy"] * split[2]), split[2]))
        training["bc"] = bc
    dagger = [r for r in rows if r.get("phase") == "dagger"]
    if dagger:
        training["dagger"] = {"iterations": len(dagger)}
    rl = [r for r in rows if r.get("phase") == "rl" and r.get("iteration")]
    if rl:
        training["rl"] = {"iterations": rl[-1]["iteration"], "env_steps": rl[-1].get("env_steps")}
    return training


def _evaluation(report: dict) -> dict | None:
    if not _finite(report.get("success_rate")) or not report.get("eval_episodes"):
        return None
    episodes = int(report["eval_episodes"])
    success = float(report["success_rate"])
    return {"episodes": episodes, "seed_base": EVAL_SEED_BASE, "success_rate": success,
            "success_interval_95": list(wilson_interval(round(success * episodes), episodes)),
            "decision_accuracy": report.get("decision_accuracy"),
            "distinct_decision_accuracy": report.get("distinct_decision_accuracy"),
            "mean_return": report.get("mean_return"), "mean_length": report.get("mean_length"),
            "model": "the torch fp32 model at the end of cerl-train"}


def _finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _plain(value: Any) -> Any:
    """JSON-ready: NaN and infinities become null, tuples lists."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
