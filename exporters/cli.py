"""``cerl-export model.pt``: checkpoint -> verified ONNX (+ int8, + ``.cerl`` bundle).

Steps, each of which must pass before the next runs and before anything is reported as written:

1. load the checkpoint (plain weights only: ``torch.load(weights_only=True)``);
2. gather real observations: the label store next to the checkpoint (``labels.sqlite``) or
   seeded rollouts of the checkpoint's task at its image size (seeds below 1_000_000);
3. export fp32 ONNX (dynamo, opset 18, one file, cerl metadata), ``onnx.checker`` full check,
   parity against torch (max |dp| <= 1e-5, 100% identical greedy decisions); only then is the
   file moved to its final path;
4. ``--quantize int8``: static QDQ int8 calibrated on a disjoint set of observations, checked,
   compared with fp32 (decision agreement, gated by ``--min-agreement``) and with the expert
   labels (accuracy), and timed against fp32 one image per call, side by side;
5. ``--bundle out.cerl``: tree + vocabulary + model (the int8 one when quantized) + a probe set
   (``--probe-samples`` calibration images with the fp32 model's p(true), which ``Runtime.load``
   checks again on the deployment machine) + the model card ``card.json``, built from the
   checkpoint and the run folder beside it (:mod:`exporters.model_card`), read back and verified
   before it is moved into place.

``--input-size HxW`` puts the area resize to the model's size in front of both graphs
(:mod:`exporters.resize_graph`): each takes ``[batch, H, W, 3]`` camera frames, is checked against
the numpy resize + torch (fp32) or + the int8 model (int8) on camera frames before it is written,
and records ``cerl.resize`` (the bundle: ``info.resize``; its probe images are then H x W). A model
trained on an own env puts that env's options (the checkpoint's ``env``) into the bundle as
``env.json``.

The int8 model records in ``cerl.quantization`` (and the bundle in ``info.quantization``) its
configuration, the CPU it was calibrated on, and the CPU and figures of the agreement check.

Every model and bundle passes the deployment runtime's own loading (``cerl_deploy``: metadata,
signature, vocabulary against the tree) before it is moved into place, so "verified" means
``cerl-run`` accepts it. Before anything is written, the checkpoint's vocabulary and tree are
checked against what the runtime will require, and every output path must be distinct.

``cerl-export --verify-bundle out.cerl`` checks an existing bundle as ``Runtime.load`` does and
prints its model card (Markdown) and manifest; it needs neither torch nor onnx.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from pathlib import Path

import click

from cerl_deploy.bundle import read_bundle, write_bundle
from cerl_deploy.cli import (Command, check_output_path, emit_json, json_option, json_to_stdout, progress_bar,
                             quiet_option, reports_errors, text_echo, version_option)
from cerl_deploy.cpu import describe_cpu
from cerl_deploy.errors import CerlError
from cerl_deploy.frames import RESIZE, GraphResize, parse_input_size, resize_batch
from cerl_deploy.model_card import card_text
from cerl_deploy.tasks.env_spec import env_options, pop_options
from cerl_deploy.probe import ProbeSet


def int8_path_for(output: Path) -> Path:
    """``model.onnx`` -> ``model.int8.onnx``."""
    if output.suffix == ".onnx":
        return output.with_name(output.stem + ".int8.onnx")
    return output.with_name(output.name + ".int8.onnx")


def _size(path: Path) -> str:
    n = path.stat().st_size
    return f"{n / 2**20:.1f} MiB" if n >= 2**20 else f"{n / 1024:.1f} KiB"


def _temp_sibling(path: Path, suffix: str = ".tmp.onnx") -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.{time.monotonic_ns()}{suffix}")


TRAIN_MODULES = ("torch", "onnx", "onnxscript", "tqdm", "matplotlib")
"""What only the ``[train]`` extra installs (see pyproject.toml)."""


@contextlib.contextmanager
def _needs_train_extra():
    """A base install has the exporter's code but not torch and onnx: say so in one line."""
    try:
        yield
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] not in TRAIN_MODULES:
            raise
        raise CerlError(f"cerl-export needs torch and onnx ({exc.name} is not installed): "
                        "pip install 'cerl-deploy[train]'") from None


OPTION_GROUPS = [
    ("Output", ("output", "quantize", "bundle_path", "probe_samples")),
    ("Observations", ("input_size", "env_name", "env_kwargs", "obs_key", "image_from", "action_map", "success_key",
                      "oracle", "max_steps", "no_label_store", "parity_samples", "calibration_samples")),
    ("Checks", ("atol", "min_agreement", "device", "bench_repeats", "threads", "verify_path")),
]


@click.command(cls=Command, context_settings={"help_option_names": ["-h", "--help"]}, option_groups=OPTION_GROUPS,
               renamed={"--output": "--out"})  # one spelling across the tools: -o/--out
@version_option("cerl-export")
@click.argument("checkpoint", required=False)
@click.option("-o", "--out", "output", type=click.Path(dir_okay=False),
              help="fp32 ONNX path [default: model.onnx next to the checkpoint]; int8 goes to NAME.int8.onnx.")
@click.option("--quantize", type=click.Choice(["int8"]), help="Also write a static QDQ int8 model.")
@click.option("--bundle", "bundle_path", type=click.Path(dir_okay=False),
              help="Also write a .cerl bundle (tree, vocabulary, model; the int8 model with --quantize).")
@click.option("--parity-samples", type=click.IntRange(min=1), default=256, show_default=True,
              help="Observations for the parity check (and the int8 comparison).")
@click.option("--calibration-samples", type=click.IntRange(min=1), default=256, show_default=True,
              help="Observations for int8 calibration (disjoint from the parity ones).")
@click.option("--input-size", metavar="HxW",
              help="Camera frame size: put the area resize to the model's size inside the graph, which then "
                   "takes uint8[batch, H, W, 3] (cerl.resize; see docs/formats.md).")
@click.option("--env", "env_name",
              help="Env for the rollouts: a built-in task, a gymnasium id or module:Class with the own-env options "
                   "[default: the checkpoint's task, with the options it recorded].")
@env_options
@click.option("--no-label-store", is_flag=True, help="Use rollouts even if labels.sqlite sits next to the checkpoint.")
@click.option("--atol", type=click.FloatRange(min=0), default=1e-5, show_default=True,
              help="Largest allowed |p_onnx - p_torch|.")
@click.option("--min-agreement", type=click.FloatRange(0, 1), default=0.99, show_default=True,
              help="Smallest int8-vs-fp32 decision agreement accepted (0 disables the gate).")
@click.option("--probe-samples", type=click.IntRange(min=0), default=32, show_default=True,
              help="Images in the bundle's probe set, checked by Runtime.load where the bundle runs (0: none).")
@click.option("--bench-repeats", type=click.IntRange(min=0), default=300, show_default=True,
              help="Single-image calls per model for the int8/fp32 speed ratio (0: skip).")
@click.option("--threads", type=click.IntRange(min=1), default=1, show_default=True,
              help="onnxruntime intra-op threads for the speed measurement.")
@click.option("--device", default="cpu", show_default=True, metavar="auto|cpu|cuda[:N]",
              help="torch device of the parity check's reference (auto = cuda when available).")
@json_option()
@click.option("--verify-bundle", "verify_path", type=click.Path(dir_okay=False),
              help="Only verify an existing .cerl bundle and print its model card and manifest.")
@quiet_option
@reports_errors
def main(checkpoint: str | None, output: str | None, quantize: str | None, bundle_path: str | None,
         parity_samples: int, calibration_samples: int, input_size: str | None, env_name: str | None,
         no_label_store: bool, atol: float, min_agreement: float, probe_samples: int, bench_repeats: int,
         threads: int, device: str, json_path: str | None, verify_path: str | None, quiet: bool,
         **env_values) -> None:
    """Export a cerl checkpoint to a verified, self-contained ONNX model.

    \b
    Examples:
      cerl-export runs/numberline/model.pt                      # -> runs/numberline/model.onnx
      cerl-export runs/numberline/model.pt --quantize int8 --bundle numberline.cerl
      cerl-export runs/mine/model.pt --input-size 480x640 --bundle mine.cerl   # camera frames resized in the graph
      cerl-export --verify-bundle numberline.cerl --json        # the card and manifest as JSON
    """
    if verify_path is not None:
        if checkpoint is not None:
            raise CerlError("--verify-bundle takes no checkpoint argument")
        _verify_bundle(verify_path, json_path)
        return
    if checkpoint is None:
        raise CerlError("missing the checkpoint argument (cerl-export model.pt)")
    bar = progress_bar(2 + bool(quantize) + bool(bundle_path), "export", quiet, unit="step")
    try:
        export(checkpoint, output=output, quantize=quantize, bundle_path=bundle_path,
               parity_samples=parity_samples, calibration_samples=calibration_samples,
               input_size=parse_input_size(input_size) if input_size else None, env_name=env_name,
               env_options=pop_options(env_values),
               use_label_store=not no_label_store, atol=atol, min_agreement=min_agreement,
               probe_samples=probe_samples, bench_repeats=bench_repeats, threads=threads, json_path=json_path,
               echo=text_echo(json_path), on_step=lambda: bar.update(1), device=device)
    finally:
        bar.close()


def export(checkpoint: str | Path, *, output: str | Path | None = None, quantize: str | None = None,
           bundle_path: str | Path | None = None, parity_samples: int = 256, calibration_samples: int = 256,
           env_name: str | None = None, use_label_store: bool = True, atol: float = 1e-5,
           min_agreement: float = 0.99, probe_samples: int = 32, bench_repeats: int = 300, threads: int = 1,
           json_path: str | Path | None = None, input_size: tuple[int, int] | None = None,
           env_options: dict | None = None, echo=print, on_step=None, device: str = "cpu") -> dict:
    """The whole of ``cerl-export`` as a function; returns the report as plain data (and writes
    it to ``json_path`` when given; ``"-"``: prints it on stdout). ``input_size``: ``(H, W)`` of the
    camera frames, to put the area resize inside the graph (:mod:`exporters.resize_graph`);
    ``env_options``: the own-env options of ``env_name`` (:func:`cerl_deploy.tasks.env_spec.pop_options`);
    ``on_step()`` is called after each step (observations, fp32, int8, bundle): a progress bar;
    ``device``: the torch device of the parity check's reference."""
    with contextlib.ExitStack() as temps:  # the plain models behind resizing graphs live until the end
        return _export(checkpoint, output=output, quantize=quantize, bundle_path=bundle_path,
                       parity_samples=parity_samples, calibration_samples=calibration_samples, env_name=env_name,
                       use_label_store=use_label_store, atol=atol, min_agreement=min_agreement,
                       probe_samples=probe_samples, bench_repeats=bench_repeats, threads=threads,
                       json_path=json_path, input_size=input_size, env_options=env_options or {}, echo=echo,
                       on_step=on_step, device=device, temps=temps)


def _export(checkpoint, *, output, quantize, bundle_path, parity_samples, calibration_samples, env_name,
            use_label_store, atol, min_agreement, probe_samples, bench_repeats, threads, json_path, input_size,
            env_options, echo, on_step, device, temps: contextlib.ExitStack) -> dict:
    step = on_step or (lambda: None)
    json_path = None if json_path is None else str(json_path)
    # Heavy imports here, so `--help` and argument errors stay instant.
    with _needs_train_extra():
        from exporters.observations import gather_observations
        from exporters.onnx_export import ExportError, export_onnx, read_metadata
        from exporters.parity import check_parity, compare_probs, onnx_probs, session
        from exporters.quantize import QuantConfig, evaluate_int8, op_histogram, quantize_int8, record_check
        from exporters.resize_graph import camera_frames, embed_resize
        from training.checkpoint import Checkpoint
        from training.device import resolve_device

    torch_device = resolve_device(device)  # a missing GPU is a one-line error before any work
    ckpt_path = Path(checkpoint)
    if ckpt_path.is_dir():
        raise CerlError(f"{ckpt_path}: is a directory, expected a checkpoint file (model.pt)")
    _precheck_checkpoint(ckpt_path)
    out = Path(output) if output else ckpt_path.parent / "model.onnx"
    json_file = None if json_path is None or json_to_stdout(json_path) else json_path
    for path, option in ((out, "-o/--out"), (int8_path_for(out) if quantize else None, "the int8 model"),
                         (bundle_path, "--bundle"), (json_file, "--json")):
        check_output_path(path, option)  # before any work, and not naming a temporary file later
    ck = Checkpoint.load(ckpt_path)
    _check_vocabulary(ck, ckpt_path)
    out = Path(output) if output else ckpt_path.parent / "model.onnx"
    int8_out = int8_path_for(out) if quantize else None
    _check_targets(ckpt_path, {"-o/--out": out, "the int8 model": int8_out,
                               "--bundle": Path(bundle_path) if bundle_path else None,
                               "--json": Path(json_file) if json_file else None})
    size = ck.model.config.image_size
    resize = GraphResize(RESIZE, tuple(input_size), (size, size)) if input_size else None
    task = _observation_env(ck, ckpt_path, env_name, env_options, echo)
    evaluation, calibration, notes = gather_observations(
        ckpt_path, task=task, image_size=size, vocabulary=ck.vocabulary, tree=ck.tree,
        parity_count=parity_samples, calibration_count=calibration_samples if quantize else 0,
        use_store=use_label_store)
    for note in notes:
        echo(f"note: {note}")
    echo(f"{ckpt_path}: {ck.method or 'unknown method'} model for {ck.task or 'no task'}, {size}x{size}, "
         f"{len(ck.vocabulary)} queries; observations: {len(evaluation)} from {evaluation.source}")
    report: dict = {"checkpoint": str(ckpt_path), "task": ck.task, "method": ck.method, "image_size": size,
                    "vocabulary": list(ck.vocabulary), "observations": evaluation.source}
    step()

    # --- fp32: export, check, parity, then move into place -------------------------------------
    tmp = _temp_sibling(out)
    plain = _temp_path(temps, out, ".plain.onnx") if resize else tmp  # the model before the resize
    frames = (camera_frames(evaluation.images, resize.source, random=min(64, len(evaluation)))
              if resize else None)
    try:
        t0 = time.perf_counter()
        export_onnx(ck, plain)
        export_s = time.perf_counter() - t0
        parity = check_parity(ck.model, plain, evaluation.images, atol=atol, device=torch_device)
        if not parity.passed:
            raise ExportError(f"{out}: parity check failed, model not written: {parity.line()}")
        if resize:
            embed_resize(plain, tmp, resize.source, vocab_size=len(ck.vocabulary))
            # the graph on camera frames against torch on the same frames resized by cerl_deploy.frames
            resize_parity = check_parity(ck.model, tmp, frames, atol=atol, torch_images=resize_batch(frames, size),
                                         device=torch_device)
            if not resize_parity.passed:
                raise ExportError(f"{out}: the graph with the resize disagrees with the numpy resize + torch, "
                                  f"model not written: {resize_parity.line()}")
        _runtime_accepts_model(tmp, ck.tree, shown=out)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    if not resize:
        plain = out  # the written fp32 model is the plain one (int8 is quantized from it)
    meta = read_metadata(out)
    echo(f"wrote {out} ({_size(out)}, fp32, opset {_opset(out)}, exported in {export_s:.1f} s)")
    in_h, in_w = resize.source if resize else (size, size)
    echo("onnx.checker (full check): ok; one self-contained file, input images uint8[batch, "
         f"{in_h}, {in_w}, 3] -> probs float32[batch, {len(ck.vocabulary)}]")
    echo(parity.line())
    report["onnx"] = {"path": str(out), "bytes": out.stat().st_size, "metadata": meta, "parity": parity.to_dict()}
    if resize:
        echo(f"{resize.line()} (cerl.resize); {resize_parity.line().replace('observations', 'camera frames', 1)} "
             f"(torch on the frames resized by cerl_deploy.frames; {len(evaluation)} real observations at "
             f"{in_h}x{in_w}, {len(frames) - len(evaluation)} random frames)")
        report["resize"] = {**resize.to_dict(), "parity": resize_parity.to_dict()}
    bundle_model, bundle_precision = out, "fp32"
    step()

    # --- int8 ----------------------------------------------------------------------------------
    if quantize:
        assert int8_out is not None and calibration is not None
        config = QuantConfig()
        tmp8 = _temp_sibling(int8_out)
        plain8 = _temp_path(temps, int8_out, ".plain.onnx") if resize else tmp8
        try:
            quantize_int8(plain, plain8, calibration.images, config=config, image_size=size,
                          vocab_size=len(ck.vocabulary))
            q = evaluate_int8(plain, plain8, evaluation.images, evaluation.labels, evaluation.mask, config=config,
                              calibration_samples=len(calibration), bench_repeats=bench_repeats, threads=threads)
            if q.agreement_vs_fp32 < min_agreement:
                raise ExportError(f"{int8_out}: int8 decisions agree with fp32 on only {100 * q.agreement_vs_fp32:.2f}%"
                                  f" ({q.agreeing}/{q.pairs}), below --min-agreement {100 * min_agreement:.2f}%; "
                                  "int8 model not written")
            quantization = record_check(plain8, q)
            if resize:
                embed_resize(plain8, tmp8, resize.source, vocab_size=len(ck.vocabulary))
                resize_parity8 = compare_probs(onnx_probs(session(plain8), resize_batch(frames, size)),
                                               onnx_probs(session(tmp8), frames), atol, reference_name="int8 model + numpy resize")
                if not resize_parity8.passed:
                    raise ExportError(f"{int8_out}: the int8 graph with the resize disagrees with the numpy resize + "
                                      f"the int8 model, not written: {resize_parity8.line()}")
            _runtime_accepts_model(tmp8, ck.tree, shown=int8_out)
            os.replace(tmp8, int8_out)
        finally:
            tmp8.unlink(missing_ok=True)
        ops = op_histogram(int8_out)
        echo(f"wrote {int8_out} ({_size(int8_out)}, int8: {config.describe()}; calibrated on {len(calibration)} "
             f"observations from {calibration.source}; {ops.get('QuantizeLinear', 0)} QuantizeLinear nodes)")
        for line in q.lines():
            echo(line)
        if resize:
            echo(f"int8 with the {resize.line()}: {resize_parity8.line()}")
        echo(f"calibrated and checked on {describe_cpu()}; recorded in the model's cerl.quantization")
        if evaluation.source.startswith("label store"):
            echo("note: these are label-store images, i.e. the model's training data: the accuracies are "
                 "training accuracies (the int8-vs-fp32 comparison is what they are for)")
        report["int8"] = {"path": str(int8_out), "bytes": int8_out.stat().st_size,
                          "calibration": calibration.source, "quantization": quantization, **q.to_dict()}
        bundle_model, bundle_precision = int8_out, "int8"
        step()

    # --- bundle --------------------------------------------------------------------------------
    if bundle_path:
        bundle = Path(bundle_path)
        model_meta = read_metadata(bundle_model)
        info = {"precision": bundle_precision, "task": ck.task, "method": ck.method, "image_size": size,
                "tree_sha256": ck.tree.sha256, "package_version": model_meta.get("cerl.package_version", ""),
                "export_time": model_meta.get("cerl.export_time", ""), "checkpoint": ckpt_path.name,
                # Runtime.load resizes frames of another size this way (cerl_deploy.frames), or the graph does
                "resize": resize.to_dict() if resize else RESIZE}
        if quantize:
            info["quantization"] = quantization
        probe_npz = None
        if probe_samples:
            # Calibration images for int8 (the "what the model was tuned on"), else held-out ones.
            pool = calibration.images if quantize else evaluation.images
            images = pool[:probe_samples]
            if resize:  # the model takes camera frames
                images = camera_frames(images, resize.source)
            probe_npz = ProbeSet(images, onnx_probs(session(out), images)).to_bytes()
            info["probe"] = {"samples": len(images), "min_agreement": min_agreement, "reference": "fp32"}
        from exporters.model_card import build_card

        card, card_notes = build_card(ck, ckpt_path, precision=bundle_precision,
                                      int8_agreement=q.agreement_vs_fp32 if quantize else None,
                                      input_hw=resize.source if resize else None)
        for note in card_notes:
            echo(f"note: {note}")
        tmpb = _temp_sibling(bundle, ".tmp")
        try:
            write_bundle(tmpb, tree_json=ck.tree.canonical_json(), vocabulary=list(ck.vocabulary),
                         model_onnx=bundle_model.read_bytes(), info=info, probe_npz=probe_npz, card=card,
                         env=ck.env_record())
            b = read_bundle(tmpb)  # verify what was written: hashes, members, sizes
            runtime = _runtime_accepts_bundle(tmpb, shown=bundle)
            os.replace(tmpb, bundle)
        finally:
            tmpb.unlink(missing_ok=True)
        members = ("manifest.json, tree.json, vocab.json, model.onnx" + (", probe.npz" if probe_npz else "") + ", card.json"
                   + (", env.json" if b.env is not None else ""))
        echo(f"wrote {bundle} ({_size(bundle)}: {members} [{bundle_precision}]); read back and verified")
        report["bundle"] = {"path": str(bundle), "bytes": bundle.stat().st_size, "manifest": b.manifest, "card": b.card}
        if runtime.probe_report is not None:
            echo(runtime.probe_report.line())
            report["bundle"]["probe"] = runtime.probe_report.to_dict()
        step()
    emit_json(json_path, report, echo)
    return report


def _observation_env(ck, path: Path, env_name: str | None, values: dict, echo) -> str:
    """The env of the rollouts: ``--env`` with its options, else the checkpoint's task with the options
    it recorded (an own env; ``""`` for a model trained on recorded frames)."""
    from cerl_deploy.tasks.env_spec import recorded_spec, resolve_env

    name = env_name or ck.task
    if not name:
        resolve_env(None, values)  # own-env options without --env are an error
        return ""
    try:
        recorded = recorded_spec(ck.env_record(), f"{path}: env", explicit=env_name)
    except CerlError as exc:  # needed only for rollouts: a label store may make them unnecessary
        echo(f"note: the checkpoint's env options are not used ({exc})")
        recorded = None
    return resolve_env(name, values, recorded) or ""


def _temp_path(temps: contextlib.ExitStack, beside: Path, suffix: str) -> Path:
    """A temporary file next to ``beside``, removed when ``temps`` closes."""
    path = _temp_sibling(beside, suffix)
    temps.callback(path.unlink, missing_ok=True)
    return path


def _check_vocabulary(ck, path: Path) -> None:
    """What the runtime will require of the exported vocabulary, before anything is written
    (Checkpoint.load only compares its length with the model's)."""
    from cerl_deploy.bundle import check_vocabulary
    from training.checkpoint import CheckpointError

    check_vocabulary(list(ck.vocabulary), str(path), CheckpointError)
    known = set(ck.vocabulary)
    missing = [q for q in ck.tree.vocabulary if q not in known]
    if missing:
        raise CheckpointError(f"{path}: the vocabulary lacks {len(missing)} of the {len(ck.tree.vocabulary)} queries "
                              "of the checkpoint's tree: " + "; ".join(repr(q) for q in missing))


def _check_targets(checkpoint: Path, targets: dict[str, Path | None]) -> None:
    """Every output its own file, none of them the checkpoint: one would silently replace another."""
    taken = {checkpoint.resolve(): "the checkpoint"}
    for role, target in targets.items():
        if target is None:
            continue
        resolved = target.resolve()
        if taken.get(resolved) == "the checkpoint":
            raise CerlError(f"{target}: would overwrite the checkpoint; choose another output path")
        if resolved in taken:
            raise CerlError(f"{target}: given as both {taken[resolved]} and {role}; each output needs its own path")
        if target.is_dir():
            raise CerlError(f"{target}: is a directory, expected a file path")
        taken[resolved] = role


def _runtime_accepts_model(path: Path, tree, *, shown: Path) -> None:
    """The deployment runtime's own loading: metadata, signature, a warm-up run, the tree's queries."""
    from cerl_deploy.condition_model import ConditionModel
    from cerl_deploy.runtime import Runtime
    from exporters.onnx_export import ExportError

    try:
        Runtime(tree, ConditionModel.load(path, source=str(shown)))
    except CerlError as exc:
        raise ExportError(f"{exc} (the runtime refuses it; not written)") from None


def _runtime_accepts_bundle(path: Path, *, shown: Path):
    """``Runtime.load`` on the written bundle (its probe set included); returns the runtime."""
    from cerl_deploy.runtime import Runtime
    from exporters.onnx_export import ExportError

    try:
        return Runtime.load(path)
    except CerlError as exc:
        raise ExportError(f"{shown}: the runtime refuses the bundle, not written: {exc}") from None


def _precheck_checkpoint(path: Path) -> None:
    """Name junk as junk: torch.save writes a zip (legacy files start with a pickle opcode)."""
    import zipfile

    from training.checkpoint import CheckpointError

    if not path.is_file():
        return  # Checkpoint.load reports a missing file
    with path.open("rb") as fh:
        head = fh.read(2)
    if not zipfile.is_zipfile(path) and head[:1] != b"\x80":
        raise CheckpointError(f"{path}: not a torch checkpoint file (neither torch's zip format nor a legacy pickle)")


def _opset(path: Path) -> int:
    from exporters.onnx_export import load_onnx

    return max((o.version for o in load_onnx(path).opset_import if o.domain in ("", "ai.onnx")), default=0)


def _verify_bundle(path: str, json_path: str | None = None) -> None:
    """What Runtime.load checks (hashes and members, the model's metadata, signature and a warm-up
    run, vocabulary against vocab.json and the tree), torch-free; then the card and the manifest
    (with ``--json``: all of it as one JSON document)."""
    from cerl_deploy.runtime import Runtime

    if json_path is not None and not json_to_stdout(json_path):
        check_output_path(json_path, "--json")
    runtime = Runtime.load(path)
    b = read_bundle(path)
    echo = text_echo(json_path)
    echo(f"{path}: valid cerl bundle (format version {b.manifest['format_version']}), "
         f"{len(b.vocabulary)} queries, model {len(b.model_onnx) / 2**20:.1f} MiB")
    echo(runtime.probe_report.line() if runtime.probe_report else
         "probe set: none in this bundle (the model's faithfulness on this CPU is not checked)")
    if json_path is not None:
        emit_json(json_path, {"bundle": str(path), "valid": True, "format_version": b.manifest["format_version"],
                              "queries": len(b.vocabulary), "model_bytes": len(b.model_onnx),
                              "probe": runtime.probe_report.to_dict() if runtime.probe_report else None,
                              "card": b.card, "manifest": b.manifest}, echo)
        return
    echo(card_text(b.card))
    echo(json.dumps(b.manifest, indent=2, sort_keys=True))


if __name__ == "__main__":  # pragma: no cover
    main()
