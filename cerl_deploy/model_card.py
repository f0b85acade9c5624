"""The model card of a bundle (``card.json``) and its short Markdown rendering.

``cerl-export --bundle`` writes the card from the checkpoint and the run folder beside it
(:mod:`exporters.model_card`); ``cerl-export --verify-bundle`` and ``cerl-run --bundle X --info``
print :func:`render_markdown` of it. The card is plain JSON (:func:`cerl_deploy.bundle.check_card`)::

    card_version     1
    task             the built-in task the model was trained and evaluated on
    tree             {"sha256", "queries" (count), "actions"}
    method           {"name" (as asked: cerl, bc, ...), "resolved" (rl_f, ...), "init", "er_coef",
                      "profile", "seed", "options": {the settings that shaped the model}}
    expert           {"kind" (oracle / vlm), "noise", "noise_per_query", "vlm_model",
                      "labels_bought", "budget", "usage" (a VLM's requests, tokens, cost)}
    training         {"bc": {"epochs_run", "best_epoch", "split", "val_accuracy", "test_accuracy",
                             "test_accuracy_interval_95"}, "rl": {"iterations", "env_steps"},
                      "dagger": {"iterations"}}
    evaluation       {"episodes", "seed_base", "success_rate", "success_interval_95",
                      "decision_accuracy", "distinct_decision_accuracy", "mean_return",
                      "mean_length", "model"} or null when the checkpoint has none
    deployed_model   {"precision", "int8_agreement_vs_fp32" (int8 only)}
    input            {"image_size", "shape", "resize_policy"}
    parameters       {"deployed", "critic_training_only", "image_encoder" (table3 / pooled), "definition"}
    license, intended_use, out_of_scope, sources (the files the card was built from)

Intervals are 95% Wilson score intervals (:func:`cerl_deploy.stats.wilson_interval`). Every part
but ``card_version`` may be missing or null; the rendering says "not recorded" for it. A card
comes from a file that may be hostile: rendering reads only values of the expected types and
prints strings without control characters, shortened.
"""

from __future__ import annotations

from typing import Any

CARD_VERSION = 1
LICENSE = "MIT"
RESIZE_POLICY = ("none: the model takes exactly {n}x{n} uint8 RGB images and does not resize; "
                 "render or resize frames to {n}x{n} before calling it (another size is refused)")
GRAPH_RESIZE_POLICY = ("area inside the graph: the model takes {h}x{w} uint8 RGB camera frames and resizes them to "
                       "{n}x{n} by area averaging itself (cerl.resize; the exact steps of cerl_deploy.frames.resize_image)")
PARAMETER_DEFINITION = (
    "deployed parameters: the trained parameters of what the exported model computes (image encoder, "
    "query encoder, actor head), i.e. all but the critic, which only PPO training uses; the same number "
    "as cerl.parameter_count in the ONNX metadata. report.json's parameter_count adds the critic. The "
    "graph's weight tensors can hold fewer numbers: the exporter folds the image-independent query "
    "encoding into constants.")
NOT_RECORDED = "not recorded"


def intended_use(task: str, image_size: int) -> str:
    return (f"Answering the condition queries of this bundle's behavior tree on {image_size}x{image_size} "
            f"frames of the {task!r} environment, with greedy decisions (p(true) >= 0.5), as the tree's "
            "condition nodes; research and prototyping.")


OUT_OF_SCOPE = ("Other environments, image styles or sizes, queries outside the vocabulary, and safety-critical "
                "control: the results hold for the evaluation episodes named here only.")


def card_text(card: dict | None) -> str:
    """What the CLIs print: the card as Markdown, or a line saying the bundle has none."""
    return "model card: none in this bundle" if card is None else render_markdown(card)


def render_markdown(card: Any) -> str:
    """A short Markdown page of a card (a dict as :func:`cerl_deploy.bundle.read_bundle` returns it)."""
    card = card if isinstance(card, dict) else {}
    task = _text(card.get("task"))
    method = _part(card, "method")
    expert = _part(card, "expert")
    lines = [f"# Model card: {task}", ""]
    tree = _part(card, "tree")
    lines += [f"- **Task**: {task}",
              f"- **Tree**: sha256 `{_text(tree.get('sha256'))}`, {_count(tree.get('queries'))} queries, actions "
              + (", ".join(_text(a) for a in tree["actions"][:20]) if isinstance(tree.get("actions"), list) else NOT_RECORDED),
              f"- **Method**: {_method_line(method)}"]
    options = method.get("options")
    if isinstance(options, dict) and options:
        lines.append("- **Options**: " + ", ".join(f"{_text(k, 40)}={_value(v)}" for k, v in list(options.items())[:24]))
    lines += [f"- **Expert**: {_expert_line(expert)}",
              f"- **Labels bought**: {_count(expert.get('labels_bought'))}"
              + (f" of a budget of {_count(expert['budget'])}" if _is_number(expert.get("budget")) else "")]
    usage = expert.get("usage")
    if isinstance(usage, dict) and _is_number(usage.get("cost_usd")):
        lines.append(f"- **Expert cost**: US${usage['cost_usd']:.4f} ({_count(usage.get('answers'))} answers, "
                     f"{_count(usage.get('prompt_tokens'))} prompt + {_count(usage.get('completion_tokens'))} completion tokens)")
    lines += ["", "## Results", ""] + _training_lines(_part(card, "training")) + _evaluation_lines(card.get("evaluation"))
    deployed = _part(card, "deployed_model")
    lines += ["", "## Deployment", "",
              f"- **Precision**: {_text(deployed.get('precision'))}"
              + (f" (int8 decisions agree with fp32 on {_pct(deployed['int8_agreement_vs_fp32'])})"
                 if _is_number(deployed.get("int8_agreement_vs_fp32")) else "")]
    inputs = _part(card, "input")
    lines += [f"- **Input**: {_text(inputs.get('shape'))}",
              f"- **Resize policy**: {_text(inputs.get('resize_policy'), 300)}"]
    params = _part(card, "parameters")
    lines += [f"- **Parameters**: {_count(params.get('deployed'))} deployed"
              + (f" (the critic's {_count(params['critic_training_only'])} are training-only, not in the bundle)"
                 if _is_number(params.get("critic_training_only")) else ""),
              f"  ({_text(params.get('definition'), 500)})",
              *([f"- **Image encoder**: {_text(params['image_encoder'])}"
                 + (" (the paper's Table 3)" if params["image_encoder"] == "table3" else "")]
                if isinstance(params.get("image_encoder"), str) else []),
              f"- **License**: {_text(card.get('license'))}",
              f"- **Intended use**: {_text(card.get('intended_use'), 500)}",
              f"- **Out of scope**: {_text(card.get('out_of_scope'), 500)}"]
    sources = card.get("sources")
    if isinstance(sources, list) and sources:
        lines.append("- **Built from**: " + ", ".join(_text(s, 80) for s in sources[:12]))
    return "\n".join(lines)


def _method_line(method: dict) -> str:
    if not method:
        return NOT_RECORDED
    line = _text(method.get("name"))
    details = [f"{key} {_value(method[key])}" for key in ("resolved", "init", "er_coef", "profile", "seed")
               if method.get(key) is not None]
    return line + (f" ({', '.join(details)})" if details else "")


def _expert_line(expert: dict) -> str:
    kind = expert.get("kind")
    if kind is None:
        return NOT_RECORDED
    line = _text(kind)
    if kind == "vlm" and expert.get("vlm_model"):
        line += f" {_text(expert['vlm_model'])}"
    if _is_number(expert.get("noise")) and expert["noise"]:
        line += f", answers flipped with probability {_value(expert['noise'])}"
    if isinstance(expert.get("noise_per_query"), dict) and expert["noise_per_query"]:
        line += " (and per query: " + ", ".join(f"{_text(q, 60)!r} {_value(r)}" for q, r in
                                                 list(expert["noise_per_query"].items())[:8]) + ")"
    return line


def _training_lines(training: dict) -> list[str]:
    lines = []
    bc = training.get("bc")
    if isinstance(bc, dict):
        line = f"- **BC fit**: {_count(bc.get('epochs_run'))} epochs, weights of epoch {_count(bc.get('best_epoch'))}"
        split = bc.get("split")
        if isinstance(split, list) and len(split) == 3 and all(_is_number(x) for x in split):
            line += f"; split {split[0]:,}/{split[1]:,}/{split[2]:,} train/validation/test pairs"
        if _is_number(bc.get("val_accuracy")):
            line += f"; validation accuracy {_pct(bc['val_accuracy'])}"
        if _is_number(bc.get("test_accuracy")):
            line += f", test accuracy {_pct(bc['test_accuracy'])}{_interval(bc.get('test_accuracy_interval_95'))}"
        lines.append(line)
    dagger = training.get("dagger")
    if isinstance(dagger, dict):
        lines.append(f"- **DAgger**: {_count(dagger.get('iterations'))} iterations")
    rl = training.get("rl")
    if isinstance(rl, dict):
        lines.append(f"- **PPO**: {_count(rl.get('iterations'))} iterations, {_count(rl.get('env_steps'))} env steps")
    return lines or ["- **Training**: " + NOT_RECORDED]


def _evaluation_lines(evaluation: Any) -> list[str]:
    if not isinstance(evaluation, dict) or not _is_number(evaluation.get("success_rate")):
        return ["- **Evaluation**: " + NOT_RECORDED + " (the checkpoint carries no evaluation)"]
    episodes = evaluation.get("episodes")
    where = f"{_count(episodes)} fixed episodes"
    if _is_number(evaluation.get("seed_base")):
        where += f" (seeds {evaluation['seed_base']:,} + i)"
    lines = [f"- **Evaluation** ({_text(evaluation.get('model'), 120)}, greedy, {where}):",
             f"  - success rate {_pct(evaluation['success_rate'])}{_interval(evaluation.get('success_interval_95'))}"]
    if _is_number(evaluation.get("decision_accuracy")):
        line = f"  - decision accuracy {_pct(evaluation['decision_accuracy'])} (against the oracle, over the decisions taken"
        if _is_number(evaluation.get("distinct_decision_accuracy")):
            line += f"; {_pct(evaluation['distinct_decision_accuracy'])} of the distinct image-query pairs"
        lines.append(line + ")")
    if _is_number(evaluation.get("mean_return")) and _is_number(evaluation.get("mean_length")):
        lines.append(f"  - mean return {evaluation['mean_return']:.3f}, mean length {evaluation['mean_length']:.1f} steps")
    return lines


# --- reading hostile values safely ----------------------------------------------------------------
def _part(card: dict, key: str) -> dict:
    value = card.get(key)
    return value if isinstance(value, dict) else {}


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _text(value: Any, limit: int = 120) -> str:
    """A printable one-line string of at most ``limit`` characters ("not recorded" for None)."""
    if value is None or isinstance(value, (dict, list)):
        return NOT_RECORDED
    text = "".join(c if c.isprintable() else " " for c in str(value))
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _value(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (dict, list)):
        return _text(str(value), 60)
    return _text(value, 60)


def _count(value: Any) -> str:
    return f"{value:,}" if isinstance(value, int) and not isinstance(value, bool) else NOT_RECORDED


def _pct(value: float) -> str:
    return f"{100 * value:.1f}%"


def _interval(value: Any) -> str:
    if isinstance(value, list) and len(value) == 2 and all(_is_number(v) for v in value):
        return f" (95% CI {100 * value[0]:.1f}-{100 * value[1]:.1f}%)"
    return ""
