"""``cerl-label``: buy expert labels for recorded frames (no simulator), or import human ones.

    cerl-label FRAMES --tree T.json --expert vlm --vlm-base-url URL --vlm-model M --budget 500 --out DIR
    cerl-label FRAMES --tree T.json --labels annotations.csv --out DIR
    cerl-train --frames DIR --tree T.json --method bc --out RUN

``FRAMES`` is a folder of PNG / JPEG files with an optional ``frames.jsonl`` (``file``, ``text``:
the frame's context for the prompt) or an ``.npz`` (:mod:`cerl_deploy.frames`). Frames are resized
to ``--image-size`` by the area resize (``--image-size 0``: no resizing; the frames must then
share one size).

What is asked (``--queries``):

- ``visited`` (default, the paper's BC data): each frame is ticked through the tree with the
  expert's own answers, so it asks exactly the queries the tree visits given those answers;
- ``all``: every query of the tree for every frame.

Frames are labelled in file order, as many at once as the VLM's ``--vlm-concurrency``, until the
budget is spent. The labels go to ``DIR/labels.sqlite`` (:mod:`training.label_store`) through a
:class:`~training.experts.LabelingSession`: committed before use, budgeted per expert, and never
bought twice, so a rerun (after a crash, or with a larger ``--budget``) continues where the last
one stopped. ``DIR/label_report.json`` says what was bought, and with a VLM what it cost
(``DIR/expert_usage.json`` sums over reruns).

``DIR/frame_keys.jsonl`` lists each labelled frame's file and image key (``file``, ``image_key``):
the frames whose labels are complete (or that an imported file labels), merged over reruns. The
store keeps one label per distinct image, query and source, and ``cerl-train --frames`` uses this
list to train on one row per labelled frame, so that a state the log shows twice weighs twice, as
it does in BC in the env.

``--labels FILE`` imports annotators' labels instead: a CSV with the header ``frame,query,answer``
or JSON lines ``{"frame": ..., "query": ..., "answer": ...}``; ``answer`` is true/false, yes/no or
1/0. Every row is checked (the frame exists, the query is one of the tree's) before any is stored.
"""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import click

from cerl_deploy.cli import (Command, emit_json, json_option, progress_bar, quiet_option, reports_errors, text_echo,
                             version_option)
from cerl_deploy.jsonio import write_json
from cerl_deploy.errors import CerlError, ExpertUnavailable
from cerl_deploy.executor import Executor
from cerl_deploy.frames import RESIZE
from cerl_deploy.safe_json import jsonl_rows
from cerl_deploy.tasks.recorded_frames import Frames, load_frames
from cerl_deploy.tree import TreeSpec
from cerl_deploy.experts.vlm.options import pop_vlm_config, vlm_options
from cerl_deploy.experts.base import ExpertAnswer, LabelRequest
from training.experts import LabelingSession
from training.label_store import LabelStore
from training.run_files import read_json

STORE = "labels.sqlite"
CONFIG = "label_config.json"
REPORT = "label_report.json"
USAGE = "expert_usage.json"
FRAME_KEYS = "frame_keys.jsonl"
QUERY_MODES = ("visited", "all")


class _Missing(Exception):
    def __init__(self, query_id: int):
        self.query_id = query_id


def pending_queries(executor: Executor, answers: dict[int, bool]) -> int | None:
    """The first query a tick needs that ``answers`` lacks, or ``None`` when the tick completes."""

    def decide(query_id: int) -> bool:
        if query_id not in answers:
            raise _Missing(query_id)
        return answers[query_id]

    try:
        executor.tick(decide)
    except _Missing as missing:
        return missing.query_id
    return None


def label_frames(frames: Frames, spec: TreeSpec, session: LabelingSession, queries: str = "visited",
                 parallel: int = 1, labelled: list[int] | None = None) -> dict:
    """Buy the labels of ``frames`` (see the module docstring); returns counts for the report.
    ``labelled`` gets the index of every frame whose labels are complete, in frame order."""
    vocabulary = spec.vocabulary
    executor = Executor(spec)
    answers: list[dict[int, bool]] = [{} for _ in frames.names]
    done = [False] * len(frames.names)
    next_frame, active = 0, []
    out_of_budget = False

    def request(frame: int, query_id: int) -> LabelRequest:
        return LabelRequest(frames.images[frame], vocabulary[query_id], frames.texts[frame], episode=frame, step=0)

    while not out_of_budget:
        while len(active) < max(1, parallel) and next_frame < len(frames.names):
            active.append(next_frame)
            next_frame += 1
        if not active:
            break
        asks: list[tuple[int, int]] = []
        for frame in active:
            if queries == "all":
                asks += [(frame, q) for q in range(len(vocabulary)) if q not in answers[frame]]
            else:
                missing = pending_queries(executor, answers[frame])
                if missing is not None:
                    asks.append((frame, missing))
        labels = session.try_label([request(f, q) for f, q in asks]) if asks else []
        for (frame, query_id), label in zip(asks, labels):
            if label is None:
                out_of_budget = True
            else:
                answers[frame][query_id] = label
        still = []
        for frame in active:
            complete = (len(answers[frame]) == len(vocabulary) if queries == "all"
                        else pending_queries(executor, answers[frame]) is None)
            if complete:
                done[frame] = True
            else:
                still.append(frame)
        active = still
    if labelled is not None:
        labelled += [i for i, complete in enumerate(done) if complete]
    return {"frames": len(frames.names), "frames_labelled": sum(done),
            "labels_asked": sum(len(a) for a in answers), "stopped_by_budget": out_of_budget}


# --- importing annotators' labels -----------------------------------------------------------------
_TRUE, _FALSE = {"true", "yes", "1", "t", "y"}, {"false", "no", "0", "f", "n"}


def read_label_rows(path: Path) -> list[tuple[int, str, str, object]]:
    """``(line, frame, query, answer)`` rows of a CSV (header frame,query,answer) or JSON-lines file."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise CerlError(f"{path}: cannot read ({exc.strerror or exc})") from None
    rows = []
    if path.suffix.lower() in (".jsonl", ".json"):
        for number, row in jsonl_rows(text, path):
            if not isinstance(row, dict) or any(k not in row for k in ("frame", "query", "answer")):
                raise CerlError(f"{path}:{number}: expected an object with frame, query and answer")
            rows.append((number, str(row["frame"]), str(row["query"]), row["answer"]))
        return rows
    reader = csv.DictReader(text.splitlines())
    if reader.fieldnames is None or any(k not in reader.fieldnames for k in ("frame", "query", "answer")):
        raise CerlError(f"{path}:1: expected the header frame,query,answer, got {reader.fieldnames}")
    for number, row in enumerate(reader, 2):
        rows.append((number, row["frame"], row["query"], row["answer"]))
    return rows


def parse_answer(value: object, where: str) -> bool:
    if isinstance(value, bool):
        return value
    text = str(value).strip().lower()
    if text in _TRUE:
        return True
    if text in _FALSE:
        return False
    raise CerlError(f"{where}: answer {value!r} is not true/false, yes/no or 1/0")


def import_labels(path: Path, frames: Frames, spec: TreeSpec, store: LabelStore, source: str,
                  labelled: list[int] | None = None) -> int:
    """Check every row, then store them all (one transaction); returns the rows newly stored.
    ``labelled`` gets the index of every frame the file labels, in frame order."""
    index = frames.index()
    requests, answers = [], []
    for number, frame, query, answer in read_label_rows(path):
        where = f"{path}:{number}"
        if frame not in index:
            raise CerlError(f"{where}: frame {frame!r} is not in {frames.source}")
        if query not in spec.vocabulary:
            raise CerlError(f"{where}: query {query!r} is not a condition of {spec.source}")
        i = index[frame]
        requests.append(LabelRequest(frames.images[i], query, frames.texts[i], episode=i, step=0))
        answers.append(ExpertAnswer(parse_answer(answer, where), f"imported from {path.name}:{number}"))
    before = store.count(source)
    if requests:
        store.add_many(requests, answers, source)
    if labelled is not None:
        labelled += sorted({request.episode for request in requests})
    return store.count(source) - before


# --- the command ----------------------------------------------------------------------------------
def read_frame_keys(path: Path) -> list[tuple[str, str]]:
    """``(file, image key)`` per line of a ``frame_keys.jsonl``."""
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise CerlError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    entries = []
    for number, row in jsonl_rows(text, path):
        if not (isinstance(row, dict) and isinstance(row.get("file"), str) and isinstance(row.get("image_key"), str)):
            raise CerlError(f"{path}:{number}: expected {{\"file\": ..., \"image_key\": ...}}")
        entries.append((row["file"], row["image_key"]))
    return entries


def record_frame_keys(out: Path, frames: Frames, labelled: list[int]) -> None:
    """List the ``labelled`` frames' (file, image key) in ``OUT/frame_keys.jsonl``. Frames already
    listed keep their place (a file whose image changed takes its new key); new ones come last.
    The file is replaced whole, so an interrupted write leaves the old list."""
    path = out / FRAME_KEYS
    entries = dict(read_frame_keys(path)) if path.exists() else {}
    for i in labelled:
        entries[str(frames.names[i])] = LabelStore.image_key(frames.images[i])
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(json.dumps({"file": f, "image_key": k}) + "\n" for f, k in entries.items()), encoding="utf-8")
    tmp.replace(path)


def _check_folder(out: Path, config: dict) -> None:
    path = out / CONFIG
    if path.exists():
        before = read_json(path)
        changed = [k for k in ("tree_sha256", "image_size", "resize") if before.get(k) != config[k]]
        if changed:
            raise CerlError(f"{path}: {out} holds labels for another {', '.join(changed)}; use a new --out")
    write_json(path, config)


OPTION_GROUPS = [
    ("Frames and tree", ("tree_path", "image_size", "queries")),
    ("Expert", ("expert", "budget", "seed")),
    ("VLM", ("vlm_*",)),
    ("Import", ("labels_path", "source")),
    ("Output", ("out",)),
]


@click.command(cls=Command, context_settings={"help_option_names": ["-h", "--help"]}, option_groups=OPTION_GROUPS)
@version_option("cerl-label")
@click.argument("frames_path", metavar="FRAMES", type=click.Path())
@click.option("--tree", "tree_path", required=True, type=click.Path(dir_okay=False), help="Behavior tree JSON.")
@click.option("-o", "--out", required=True, type=click.Path(file_okay=False),
              help="Folder of the label store and reports.")
@click.option("--expert", type=click.Choice(["vlm"]), default=None, help="Who labels (a VLM: --vlm-base-url, --vlm-model).")
@click.option("--labels", "labels_path", type=click.Path(dir_okay=False), default=None,
              help="Import annotators' labels (CSV frame,query,answer or JSON lines) instead of --expert.")
@click.option("--source", default="human", show_default=True, help="Store name of imported labels.")
@click.option("--budget", type=click.IntRange(min=0), default=None, help="Labels to buy (required with --expert).")
@click.option("--queries", type=click.Choice(QUERY_MODES), default="visited", show_default=True,
              help="visited: the queries the tree visits given the expert's answers; all: every query.")
@click.option("--image-size", type=click.IntRange(min=0), default=128, show_default=True,
              help="Resize frames to this square side (area averaging); 0 keeps them as they are.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seeds the VLM client.")
@vlm_options
@json_option("the report (what was bought or imported, and its cost)")
@quiet_option
@reports_errors
def main(frames_path, tree_path, out, expert, labels_path, source, budget, queries, image_size, seed, quiet,
         json_path, **vlm_settings) -> None:
    """Label recorded frames along the tree (or import labels) into OUT/labels.sqlite.

    \b
    Examples:
      cerl-label frames/ --tree tree.json --expert vlm --vlm-base-url http://localhost:8000/v1 \\
          --vlm-model Qwen/Qwen2-VL-7B-Instruct --budget 500 --out labels/
      cerl-label frames/ --tree tree.json --labels annotations.csv --out labels/ --json
    """
    echo = text_echo(json_path)  # --json: stdout holds the JSON alone
    if (expert is None) == (labels_path is None):
        raise CerlError("give --expert vlm (buy labels) or --labels FILE (import them), one of the two")
    vlm = pop_vlm_config(expert or "", vlm_settings)
    if expert is not None and budget is None:
        raise CerlError("--expert vlm needs --budget (the labels it may buy)")
    spec = TreeSpec.load(tree_path)
    frames = load_frames(frames_path, image_size or None)
    out = Path(out)
    t0 = time.time()
    config = {"frames": str(frames_path), "tree_sha256": spec.sha256, "image_size": int(frames.images.shape[1]),
              "resize": RESIZE if image_size else "none", "queries": queries}
    if labels_path is not None:
        with LabelStore.open(out / STORE) as store:
            _check_folder(out, config)
            named: list[int] = []
            added = import_labels(Path(labels_path), frames, spec, store, source, named)
            record_frame_keys(out, frames, named)
            total = store.count(source)
        report = {"source": source, "imported": added, "labels_in_store": total, "frames": len(frames.names),
                  "wall_time_s": round(time.time() - t0, 3)}
        write_json(out / REPORT, report)
        echo(f"imported {added} labels from {labels_path} ({total} from {source!r} in {out / STORE})")
        emit_json(json_path, report, echo)
        return
    report = _buy(frames, spec, out, config, vlm, seed, budget, queries, t0, quiet)
    echo(format_report(report))
    emit_json(json_path, report, echo)


def _buy(frames: Frames, spec: TreeSpec, out: Path, config: dict, vlm, seed: int, budget: int, queries: str,
         t0: float, quiet: bool = False) -> dict:
    from cerl_deploy.experts.vlm.client import VLMClient
    from cerl_deploy.experts.vlm.expert import VLMExpert
    from cerl_deploy.tasks import vlm_template
    from cerl_deploy.tasks.env_spec import FRAMES_TASK

    client = VLMClient(vlm, seed=seed)
    # recorded frames have no built-in task: the generic prompt unless --vlm-prompt
    expert = VLMExpert(client, vlm_template(FRAMES_TASK, vlm))
    before = read_json(out / USAGE) if (out / USAGE).exists() else {}

    def save_usage() -> None:
        write_json(out / USAGE, client.usage.merged(before).to_dict())

    expert.on_answer = save_usage  # spending on disk before its label is
    try:
        with LabelStore.open(out / STORE) as store:
            _check_folder(out, config)
            session = LabelingSession(expert, store, budget)
            spent_before = session.spent
            bar = progress_bar(budget, "labels", quiet, unit="label", initial=min(spent_before, budget))
            session.on_bought = lambda spent: bar.update(spent - bar.n)
            try:
                labelled: list[int] = []
                counts = label_frames(frames, spec, session, queries, parallel=vlm.concurrency, labelled=labelled)
                record_frame_keys(out, frames, labelled)
            except ExpertUnavailable as exc:
                bar.close()
                save_usage()
                raise ExpertUnavailable(f"{exc}. The {session.spent} labels bought so far are kept in {store.path}; "
                                        "rerun the same command to continue without paying for them again") from None
            bar.close()
            save_usage()
            report = {"expert": expert.name, "budget": budget, "labels_bought_now": session.spent - spent_before,
                      "labels_spent": session.spent, **counts, "queries": queries,
                      "expert_usage": client.usage.merged(before).to_dict(),
                      "expert_prices_per_1m_tokens": {"input": vlm.price_input, "output": vlm.price_output},
                      "wall_time_s": round(time.time() - t0, 3)}
    finally:
        client.close()
    write_json(out / REPORT, report)
    return report


def format_report(report: dict) -> str:
    usage = report["expert_usage"]
    return "\n".join([
        f"{report['expert']}: {report['labels_bought_now']} labels bought now, {report['labels_spent']} of "
        f"{report['budget']} spent in all",
        f"  frames labelled      {report['frames_labelled']} of {report['frames']} ({report['queries']} queries)"
        + ("; the budget ran out" if report["stopped_by_budget"] else ""),
        f"  expert requests      {usage['http_requests']:,} HTTP ({usage['http_retries']} retries, {usage['reasks']} re-asks), "
        f"{usage['failures']} failed",
        f"  expert tokens        {usage['prompt_tokens']:,} prompt + {usage['completion_tokens']:,} completion",
        f"  expert cost          US${usage['cost_usd']:.4f}",
        f"  wall time            {report['wall_time_s']:.1f} s",
    ])


if __name__ == "__main__":
    main()
