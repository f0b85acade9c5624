"""A :class:`~training.diagnose.Diagnosis` as Markdown and as a bar plot (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from cerl_deploy.jsonio import write_text  # noqa: E402
from training.diagnose import SPLITS, Confusion, Diagnosis  # noqa: E402

SPLIT_TITLES = {"expert": "expert-visited states", "learner": "learner-visited states"}


def run_title(d: Diagnosis) -> str:
    """``bc on babyai-goto, budget 3000 labels (3000 bought)``; no label count for a run without labels."""
    labels = f", budget {d.budget} labels ({d.label_total} bought)" if d.budget is not None and d.labels is not None else ""
    return f"{d.method} on {d.task}{labels}"


def _pct(value: float | None, digits: int = 1) -> str:
    return "-" if value is None or value != value else f"{100 * value:.{digits}f}%"


def _cell(c: Confusion) -> str:
    if not c.n:
        return "- (0)"
    lo, hi = c.interval
    return f"{_pct(c.accuracy)} [{100 * lo:.1f}, {100 * hi:.1f}] ({c.n})"


def _short(text: str, width: int = 70) -> str:
    return text if len(text) <= width else text[: width - 3] + "..."


def markdown(d: Diagnosis, plot_name: str | None = None) -> str:
    """The report: summary, per-query accuracy and confusion, labels bought, repetition; with
    ``plot_name``, a link to the plot (a file beside the report)."""
    rep = d.repetition
    lines = [
        f"# Diagnosis: {run_title(d)}",
        "",
        f"Run folder `{d.run_dir}`; {d.episodes} fixed evaluation episodes, played once driven by the expert "
        "(the oracle's answers) and once by the learner (the model, greedy). On every state the oracle labels "
        "every query and the model answers every query. Intervals: 95% Wilson.",
        "",
        *([f"Settings: {', '.join(f'{k} {v}' for k, v in d.settings.items())}.", ""] if d.settings else []),
        "| | expert-driven | learner-driven |",
        "|---|---|---|",
        f"| success rate | {_pct(d.success_rate['expert'])} | {_pct(d.success_rate['learner'])} |",
        f"| decision accuracy (visited decisions) | {_pct(d.decision_accuracy('expert'), 2)} | "
        f"{_pct(d.decision_accuracy('learner'), 2)} |",
        "",
        *([f"![per-query accuracy]({plot_name})", ""] if plot_name else []),
        "## Repetition against first-visit errors (learner-driven)",
        "",
        f"- {rep.decisions} visited decisions, {rep.wrong} wrong: {rep.wrong_first_visits} on a first visit of "
        f"their (image, query) pair in the episode, {rep.wrong_repeats} repeats "
        f"({_pct(rep.repeat_share_of_errors)} of the errors).",
        f"- Decision accuracy {_pct(rep.accuracy, 2)}; over first visits only {_pct(rep.first_visit_accuracy, 2)} "
        f"({rep.first_visit_decisions} decisions).",
        f"- {rep.episodes_with_repeats} episodes revisit an image (loop or stay), {rep.failed_episodes_with_repeats} "
        "of them fail.",
        "",
        "## Per query: accuracy [95% CI] (n)",
        "",
        "| query | visited, expert | visited, learner | all states, expert | all states, learner |",
        "|---|---|---|---|---|",
    ]
    for i, name in enumerate(d.names):
        cells = [_cell(d.visited[s][i]) for s in SPLITS] + [_cell(d.all_queries[s][i]) for s in SPLITS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "## Per query: confusion on visited decisions (positive = True)", "",
              "| query | expert TP / FP / FN / TN | learner TP / FP / FN / TN |", "|---|---|---|"]
    for i, name in enumerate(d.names):
        cells = [" / ".join(str(x) for x in (c.tp, c.fp, c.fn, c.tn)) for c in (d.visited[s][i] for s in SPLITS)]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "## Labels the budget bought (labels.sqlite)", ""]
    if d.labels is None:
        lines.append("No label store in the run folder (a run without expert labels).")
    else:
        lines += [f"{d.label_total} labels in the store. \"True share\" is over the labels bought; \"expert "
                  "states\" is the share of True where the expert's traversal visits the query on the "
                  "held-out episodes.", "",
                  "| query | True | False | True share | True share, expert states | flags |", "|---|---|---|---|---|---|"]
        for name, count in zip(d.names, d.labels):
            total = count.true + count.false
            share = count.true / total if total else None
            lines.append(f"| {name} | {count.true} | {count.false} | {_pct(share)} | {_pct(count.expert_true_share)} "
                         f"| {', '.join(count.flags) or '-'} |")
    lines += ["", "## Queries", ""] + [f"- **{n}**: {q}" for n, q in zip(d.names, d.vocabulary)]
    return "\n".join(lines) + "\n"


def plot(d: Diagnosis, png_path: str | Path) -> dict:
    """Horizontal bars of per-query accuracy (visited decisions, left; every state, right), one bar
    per split, each labelled with its value and drawn with its Wilson interval. Returns what was
    drawn (panel -> split -> accuracies) for tests."""
    n = len(d.names)
    fig, axes = plt.subplots(1, 2, figsize=(11, 1.6 + 0.55 * n), dpi=110, sharey=True)
    drawn: dict = {}
    height = 0.38
    for ax, (panel, table) in zip(axes, (("visited decisions", d.visited), ("every query on every state", d.all_queries))):
        drawn[panel] = {}
        for k, split in enumerate(SPLITS):
            ys = [i + (k - 0.5) * height for i in range(n)]
            accs = [c.accuracy if c.n else 0.0 for c in table[split]]
            errs = [[a - c.interval[0] if c.n else 0 for a, c in zip(accs, table[split])],
                    [c.interval[1] - a if c.n else 0 for a, c in zip(accs, table[split])]]
            ax.barh(ys, accs, height=height, xerr=errs, capsize=2, color=f"C{k}", label=SPLIT_TITLES[split],
                    error_kw={"elinewidth": 0.8})
            for y, a, c in zip(ys, accs, table[split]):
                ax.text(1.01, y, f"{100 * a:.1f}% (n={c.n})" if c.n else "n=0", va="center", fontsize=7)
            drawn[panel][split] = [c.accuracy for c in table[split]]
        ax.set_xlim(0, 1.32)
        ax.set_xticks([0, 0.25, 0.5, 0.75, 1.0])
        ax.axvline(1.0, color="0.7", linewidth=0.6)
        ax.set_xlabel("accuracy against the oracle (whiskers: 95% Wilson)", fontsize=8)
        ax.set_title(panel, fontsize=9)
    axes[0].invert_yaxis()  # the first query on top (the axes share y: invert once)
    axes[0].set_yticks(range(n))
    axes[0].set_yticklabels([_short(name, 34) for name in d.names], fontsize=8)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=8, frameon=False)
    title = run_title(d)
    fig.suptitle(f"{title}: per-query accuracy on {d.episodes} evaluation episodes", fontsize=10)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    fig.savefig(png_path)
    plt.close(fig)
    return drawn


def write_report(d: Diagnosis, run_dir: str | Path) -> tuple[Path, Path]:
    """``diagnosis.md`` and ``diagnosis.png`` in the run folder."""
    run = Path(run_dir)
    md, png = run / "diagnosis.md", run / "diagnosis.png"
    write_text(md, markdown(d, png.name))
    plot(d, png)
    return md, png
