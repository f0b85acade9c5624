"""``cerl-train --frames DIR``: BC on recorded frames labelled by ``cerl-label`` (no env).

Reads every label in ``DIR/labels.sqlite`` (bought from a VLM or imported from annotators), trains
the classifier on the 8:1:1 split of the BC phase (:func:`training.supervised.fit_supervised`) and
reports the held-out (test-split) accuracy overall and per query. There is no env to roll out, so
only ``--method bc`` is possible: RL (``rl_f``, ``rl_b``, ``cerl``) needs episodes and rewards, and
DAgger needs the learner's own states to be labelled.

Run folder: ``config.json``, ``metrics.jsonl`` (the ``bc`` rows of ``cerl-train``), ``model.pt``
(task ``""``: ``cerl-run`` needs ``--env``), ``labels.sqlite`` (a copy of the labels trained on,
where ``cerl-export`` finds its parity images) and ``report.json`` (``test_accuracy``,
``test_accuracy_per_query``, ``split``, ``labels``, ``rows``: one per labelled frame and query, see
:func:`load_labelled`).
"""

from __future__ import annotations

import time
from pathlib import Path

import click
import numpy as np

from cerl_deploy.cli import write_json
from cerl_deploy.errors import CerlError
from cerl_deploy.frames import resize_batch
from cerl_deploy.tree import TreeSpec
from training.label import STORE

NEEDS_ENV = {
    "dagger": "DAgger labels the learner's own states, which only an env can produce",
    "rl_f": "RL needs an env to roll out (episodes and rewards)",
    "rl_b": "RL needs an env to roll out (episodes and rewards)",
    "cerl": "CERL's RL phase needs an env to roll out (episodes and rewards)",
}


def main_frames(frames_dir: str, tree_path: str | None, quiet: bool, settings: dict, json_path: str | None = None) -> None:
    """The ``cerl-train --frames`` command (settings: cerl-train's parsed options)."""
    from cerl_deploy.cli import emit_json, text_echo

    method = settings["method"]
    if method in NEEDS_ENV:
        raise CerlError(f"--frames trains --method bc only: {NEEDS_ENV[method]}; recorded frames have none")
    if tree_path is None:
        raise CerlError("--frames needs the tree the frames were labelled for (--tree T.json)")
    ignored = [k for k in ("expert_noise_query", "vlm") if settings.get(k)] + (
        ["expert"] if settings.get("expert") != "oracle" else [])
    if ignored or settings.get("resume"):
        raise CerlError(f"--frames trains on labels already bought: --{(ignored or ['resume'])[0].replace('_', '-')} "
                        "does not apply (label with cerl-label)")
    report = train_on_frames(Path(frames_dir), TreeSpec.load(tree_path), settings, progress=not quiet)
    echo = text_echo(json_path)  # --json: stdout holds the JSON alone
    echo(format_report(report))
    echo(f"wrote {settings['out']}/model.pt, metrics.jsonl, report.json")
    emit_json(json_path, report, echo)


def load_labelled(frames_dir: Path, spec: TreeSpec):
    """The labels of ``frames_dir`` as BC rows: one per labelled frame and label of its image.

    The store holds one label per distinct image, query and source. With ``frame_keys.jsonl``
    (written by ``cerl-label``) each labelled frame gets the labels of its image, in frame order
    and, within a frame, in the order they were bought (the tree's traversal): the rows BC in the
    env trains on, where a state visited twice is two rows. A label whose image no listed frame
    shows (or a folder without the list, from an older cerl-label) is one row. Rows that repeat a
    pair can fall on both sides of the 8:1:1 split, as in BC in the env. Returns ``(rows, labels)``.
    """
    from training.label import FRAME_KEYS, read_frame_keys
    from training.label_store import LabelStore
    from training.supervised import LabeledPairs

    path = frames_dir / STORE
    if not path.exists():
        raise CerlError(f"{frames_dir}: no {STORE}; label the frames first (cerl-label FRAMES --tree T.json --out {frames_dir})")
    images: dict[str, np.ndarray] = {}  # one decoded image per distinct key
    answers: dict[str, list[tuple[str, bool]]] = {}
    with LabelStore.open(path) as store:
        for row in store.iter_rows():
            images.setdefault(row.image_key, row.image)
            answers.setdefault(row.image_key, []).append((row.query, row.label))
    if not answers:
        raise CerlError(f"{path}: no labels in the store")
    unknown = sorted({q for labels in answers.values() for q, _ in labels} - set(spec.vocabulary))
    if unknown:
        raise CerlError(f"{path}: labels for {unknown[0]!r}, which is not a condition of {spec.source}")
    shapes = sorted({image.shape for image in images.values()})
    if len(shapes) > 1:
        raise CerlError(f"{path}: images of {len(shapes)} shapes {shapes[:3]}; keep one label store per image size")
    keys_path = frames_dir / FRAME_KEYS
    frame_keys = [key for _, key in read_frame_keys(keys_path)] if keys_path.exists() else []
    shown = set(frame_keys)
    order = [key for key in frame_keys if key in answers] + [key for key in answers if key not in shown]
    rows = [(key, query, label) for key in order for query, label in answers[key]]
    pairs = LabeledPairs(np.empty((len(rows), *shapes[0]), np.uint8), np.empty(len(rows), np.int64), np.empty(len(rows), bool))
    for i, (key, query, label) in enumerate(rows):
        pairs.images[i], pairs.query_ids[i], pairs.labels[i] = images[key], spec.query_id(query), label
    return pairs, sum(len(labels) for labels in answers.values())


def train_on_frames(frames_dir: Path, spec: TreeSpec, settings: dict, progress: bool = True) -> dict:
    import torch

    from training.checkpoint import Checkpoint
    from training.config import TrainArgs
    from training.device import resolve_device
    from training.model import ClassifierConfig, ConditionClassifier, parameter_count
    from training.precision import prepare_model, resolve_precision
    from training.run_files import MetricsLog
    from training.supervised import GrowingSplit, evaluate_pairs, fit_supervised

    t0 = time.time()
    pairs, labels = load_labelled(frames_dir, spec)
    stored_size = pairs.images.shape[1]
    args = TrainArgs(**{**settings, "task": "", "method": "bc", "budget": labels,
                        "image_size": settings.get("image_size") or stored_size})
    try:
        cfg = args.resolved()
    except ValueError as exc:
        raise CerlError(str(exc)) from None
    device = resolve_device(cfg.device)  # before anything is written
    if pairs.images.shape[1:3] != (cfg.image_size, cfg.image_size):
        pairs.images = resize_batch(pairs.images, cfg.image_size)  # the deployment resize
    out = Path(cfg.out)
    if (out / "metrics.jsonl").exists():
        raise CerlError(f"{out} already holds a run; choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "config.json", {**cfg.to_dict(), "frames": str(frames_dir), "tree_sha256": spec.sha256})
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    precision = resolve_precision(cfg.precision, device)
    model = prepare_model(ConditionClassifier(ClassifierConfig(vocab_size=len(spec.vocabulary), image_size=cfg.image_size,
                                                               image_encoder=cfg.image_encoder)), device)
    split = GrowingSplit()
    rng = np.random.default_rng([cfg.seed, 0xB0])
    log = MetricsLog(out / "metrics.jsonl", t0)
    try:
        def on_epoch(row: dict) -> None:
            log.write(phase="bc", epoch=row["epoch"], **{"sup/val_loss": row["val_loss"], "sup/val_accuracy": row["val_accuracy"]})
            if progress:
                click.echo(f"epoch {row['epoch']}: val accuracy {row['val_accuracy']:.3f}", err=True)

        result = fit_supervised(model, pairs, cfg.supervised, rng, precision, on_epoch, split=split)
        log.write(phase="bc", bc_best_epoch=result.best_epoch, bc_epochs_run=result.epochs_run,
                  bc_val_accuracy=result.val_accuracy, bc_test_accuracy=result.test_accuracy, bc_split=list(result.sizes))
    finally:
        log.close()
    _, _, test_idx = split.indices(len(pairs), rng)
    per_query = {}
    for query_id, query in enumerate(spec.vocabulary):
        rows = test_idx[pairs.query_ids[test_idx] == query_id]
        per_query[query] = evaluate_pairs(model, pairs.take(rows), "fp32")[1] if len(rows) else None
    report = {"task": "", "frames": str(frames_dir), "method": "bc", "seed": cfg.seed, "profile": cfg.profile,
              "labels": labels, "rows": len(pairs), "split": list(result.sizes), "test_accuracy": result.test_accuracy,
              "val_accuracy": result.val_accuracy, "test_accuracy_per_query": per_query,
              "test_pairs_per_query": {q: int((pairs.query_ids[test_idx] == i).sum()) for i, q in enumerate(spec.vocabulary)},
              "parameter_count": parameter_count(model), "wall_time_s": round(time.time() - t0, 3)}
    Checkpoint(model, spec.vocabulary, spec, "", "bc", {"test_accuracy": result.test_accuracy}).save(out / "model.pt")
    _copy_store(frames_dir / STORE, out / STORE)  # cerl-export takes its parity images from it
    write_json(out / "report.json", report)
    return report


def _copy_store(source: Path, target: Path) -> None:
    """A consistent copy of a label store (SQLite's online backup: the WAL is folded in)."""
    import sqlite3

    src, dst = sqlite3.connect(source), sqlite3.connect(target)
    try:
        src.backup(dst)
    finally:
        src.close()
        dst.close()


def format_report(report: dict) -> str:
    lines = [f"bc on frames {report['frames']} (seed {report['seed']}, profile {report['profile']})",
             f"  labels               {report['labels']}   ({report['rows']} frame rows; train/val/test "
             f"{'/'.join(map(str, report['split']))})",
             f"  held-out accuracy    {100 * report['test_accuracy']:6.2f} %"]
    for query, accuracy in report["test_accuracy_per_query"].items():
        n = report["test_pairs_per_query"][query]
        lines.append(f"    {query[:48]:<48} " + (f"{100 * accuracy:6.2f} %  ({n} held out)" if accuracy is not None
                                                    else "     -    (none held out)"))
    lines.append(f"  parameters           {report['parameter_count']:,}")
    return "\n".join(lines)
