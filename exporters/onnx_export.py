"""torch -> ONNX: the condition classifier as one self-contained graph with the cerl metadata.

The graph (the runtime's contract, see :mod:`cerl_deploy.condition_model`)::

    images  uint8   [batch, H, W, 3]   raw RGB frames; scaling happens inside the graph
    probs   float32 [batch, V]         softmax(logits)[..., 1] for every vocabulary query

It is exported with the dynamo exporter (opset 18), saved as one file with the weights inside
(torch's default would write a ``.data`` sidecar) and checked with ``onnx.checker`` (full check)
plus a signature check. Metadata keys: ``cerl.format_version``, ``cerl.vocabulary``,
``cerl.image_size``, ``cerl.task``, ``cerl.tree_sha256``, ``cerl.method``,
``cerl.parameter_count``, ``cerl.package_version``, ``cerl.export_time``, ``cerl.precision``.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import tempfile
import warnings
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator

import onnx
import torch
from torch import nn

import cerl_deploy
# The graph's contract is the runtime's: one definition, in the torch-free reader.
from cerl_deploy.condition_model import FORMAT_VERSION, INPUT_NAME, META_PREFIX, OUTPUT_NAME
from cerl_deploy.errors import CerlError
from training.checkpoint import Checkpoint
from training.model import ConditionClassifier, deployed_parameter_count

BATCH_DIM = "batch"
OPSET = 18
METADATA_KEYS = ("format_version", "vocabulary", "image_size", "task", "tree_sha256", "method",
                 "parameter_count", "package_version", "export_time", "precision")
PRECISIONS = ("fp32", "int8")


class ExportError(CerlError):
    """An export that failed or produced a graph that does not pass its checks."""


class ProbsModule(nn.Module):
    """What the graph computes: ``model.probs(images)``, uint8 ``[B, H, W, 3]`` -> ``[B, V]``."""

    def __init__(self, model: ConditionClassifier):
        super().__init__()
        self.model = model

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.model.probs(images)


def exported_parameter_count(model: ConditionClassifier) -> int:
    """Parameters in the exported graph: everything but the critic (training only); the one
    definition is :func:`training.model.deployed_parameter_count`."""
    return deployed_parameter_count(model)


def utc_now() -> str:
    return datetime.now(timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")


def build_metadata(checkpoint: Checkpoint, *, precision: str = "fp32", export_time: str | None = None) -> dict[str, str]:
    """The ``cerl.*`` metadata for a checkpoint's model (all values are strings)."""
    if precision not in PRECISIONS:
        raise ExportError(f"unknown precision {precision!r}; expected one of {', '.join(PRECISIONS)}")
    model = checkpoint.model
    values = {
        "format_version": FORMAT_VERSION,
        "vocabulary": json.dumps(list(checkpoint.vocabulary), ensure_ascii=False),
        "image_size": str(model.config.image_size),
        "task": checkpoint.task,
        "tree_sha256": checkpoint.tree.sha256,
        "method": checkpoint.method,
        "parameter_count": str(exported_parameter_count(model)),
        "package_version": cerl_deploy.__version__,
        "export_time": export_time or utc_now(),
        "precision": precision,
    }
    return {META_PREFIX + k: values[k] for k in METADATA_KEYS}


def set_metadata(model: onnx.ModelProto, metadata: dict[str, str]) -> onnx.ModelProto:
    """Set (or replace) metadata props on ``model``; other keys are kept."""
    keep = {p.key: p.value for p in model.metadata_props if p.key not in metadata}
    del model.metadata_props[:]
    onnx.helper.set_model_props(model, {**keep, **{k: str(v) for k, v in metadata.items()}})
    return model


def read_metadata(path_or_model: str | Path | bytes | onnx.ModelProto) -> dict[str, str]:
    """All metadata props of an ONNX model (file path, bytes or proto) as a dict."""
    model = path_or_model if isinstance(path_or_model, onnx.ModelProto) else load_onnx(path_or_model)
    return {p.key: p.value for p in model.metadata_props}


def load_onnx(path_or_bytes: str | Path | bytes, source: str | None = None) -> onnx.ModelProto:
    """Parse an ONNX file (or its bytes) without loading external data; one-line errors."""
    if isinstance(path_or_bytes, (bytes, bytearray)):
        source = source or "<onnx bytes>"
        data = bytes(path_or_bytes)
    else:
        source = source or str(path_or_bytes)
        path = Path(path_or_bytes)
        if not path.is_file():
            raise ExportError(f"{source}: no such file" if not path.exists() else f"{source}: not a file")
        data = path.read_bytes()
    if not data:
        raise ExportError(f"{source}: empty file, not an ONNX model")
    try:
        model = onnx.load_model_from_string(data)
    except Exception as exc:  # protobuf's DecodeError and friends
        raise ExportError(f"{source}: not an ONNX model ({first_line(exc)})") from None
    if model.ir_version <= 0 or not model.HasField("graph") or not model.graph.node:
        # protobuf parses many byte strings "successfully" into an empty message
        raise ExportError(f"{source}: not an ONNX model (no IR version or no graph)")
    return model


def check_onnx(path: str | Path, *, image_size: int | None = None, vocab_size: int | None = None,
               input_hw: tuple[int, int] | None = None) -> onnx.ModelProto:
    """``onnx.checker`` (full check) plus the cerl signature; the model must be one file.
    ``input_hw``: the graph's input H, W when it resizes itself (default: ``image_size`` square)."""
    source = str(path)
    model = load_onnx(path)
    external = [t.name for t in _all_tensors(model) if t.data_location == onnx.TensorProto.EXTERNAL]
    if external:
        raise ExportError(f"{source}: {len(external)} tensors live in external data (e.g. {external[0]!r}); "
                          "expected one self-contained file")
    try:
        onnx.checker.check_model(model, full_check=True)
    except Exception as exc:
        raise ExportError(f"{source}: onnx.checker failed: {first_line(exc)}") from None
    _check_signature(model, source, image_size, vocab_size, input_hw)
    return model


def export_onnx(checkpoint: Checkpoint, path: str | Path, *, opset: int = OPSET,
                export_time: str | None = None) -> onnx.ModelProto:
    """Export ``checkpoint``'s model to ``path`` (one file, atomically written) and check it."""
    path = Path(path)
    model = checkpoint.model.eval()
    size = model.config.image_size
    wrapper = ProbsModule(model).eval()
    example = torch.randint(0, 256, (2, size, size, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    path.parent.mkdir(parents=True, exist_ok=True)
    # Export into a private folder: whatever torch writes there (a sidecar included) is seen and
    # removed, and the final path only ever holds a complete, checked file.
    with tempfile.TemporaryDirectory(dir=path.parent, prefix=f".{path.name}.") as tmpdir:
        raw = Path(tmpdir) / "raw.onnx"
        try:
            with _quiet_exporter(), torch.no_grad():
                program = torch.onnx.export(
                    wrapper, (example,), dynamo=True, opset_version=opset, verbose=False,
                    input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                    dynamic_shapes=({0: torch.export.Dim(BATCH_DIM)},),
                )
                program.save(str(raw), external_data=False)
        except CerlError:
            raise
        except Exception as exc:
            raise ExportError(f"{path}: torch.onnx export failed: {first_line(exc)}") from None
        extra = sorted(p.name for p in Path(tmpdir).iterdir() if p.name != raw.name)
        if extra:
            raise ExportError(f"{path}: the exporter wrote sidecar files {extra}; expected one self-contained file")
        proto = load_onnx(raw, source=str(path))
        _name_batch_axis(proto)
        set_metadata(proto, build_metadata(checkpoint, precision="fp32", export_time=export_time))
        proto.doc_string = (f"cerl condition classifier: {INPUT_NAME} uint8[{BATCH_DIM},{size},{size},3] -> "
                            f"{OUTPUT_NAME} float32[{BATCH_DIM},{len(checkpoint.vocabulary)}] = p(true) per query")
        final = Path(tmpdir) / "final.onnx"
        save_onnx(proto, final)
        check_onnx(final, image_size=size, vocab_size=len(checkpoint.vocabulary))
        os.replace(final, path)
    return proto


def save_onnx(model: onnx.ModelProto, path: str | Path) -> None:
    """Save as one file (weights inside), never a sidecar."""
    try:
        onnx.save_model(model, str(path), save_as_external_data=False)
    except ValueError as exc:  # protobuf's 2 GiB limit
        raise ExportError(f"{path}: cannot save as one file: {first_line(exc)}") from None
    sidecars = [p for p in Path(path).parent.glob(Path(path).name + ".data")]
    if sidecars:
        raise ExportError(f"{path}: a sidecar {sidecars[0].name} appeared; expected one self-contained file")


# --- helpers -----------------------------------------------------------------------------------
def _name_batch_axis(model: onnx.ModelProto) -> None:
    """Give the dynamic first axis of input and output the name ``batch`` (dynamo may call it s0)."""
    for value in (*model.graph.input, *model.graph.output):
        dims = value.type.tensor_type.shape.dim
        if dims and not dims[0].HasField("dim_value"):
            dims[0].dim_param = BATCH_DIM


def _check_signature(model: onnx.ModelProto, source: str, image_size: int | None, vocab_size: int | None,
                     input_hw: tuple[int, int] | None = None) -> None:
    graph = model.graph
    initializers = {t.name for t in graph.initializer}
    inputs = [i for i in graph.input if i.name not in initializers]
    if len(inputs) != 1 or inputs[0].name != INPUT_NAME:
        raise ExportError(f"{source}: expected one input {INPUT_NAME!r}, got {[i.name for i in inputs]}")
    if len(graph.output) != 1 or graph.output[0].name != OUTPUT_NAME:
        raise ExportError(f"{source}: expected one output {OUTPUT_NAME!r}, got {[o.name for o in graph.output]}")
    inp, out = inputs[0].type.tensor_type, graph.output[0].type.tensor_type
    in_dims, out_dims = _dims(inp), _dims(out)
    want_h, want_w = input_hw or (image_size, image_size)
    if (inp.elem_type != onnx.TensorProto.UINT8 or len(in_dims) != 4 or not isinstance(in_dims[0], str)
            or in_dims[3] != 3 or (want_h and in_dims[1:3] != [want_h, want_w])):
        raise ExportError(f"{source}: input {INPUT_NAME!r} is {onnx.TensorProto.DataType.Name(inp.elem_type)}"
                          f"{in_dims}; expected UINT8[batch, {want_h or 'H'}, {want_w or 'W'}, 3] "
                          "with a dynamic batch")
    if (out.elem_type != onnx.TensorProto.FLOAT or len(out_dims) != 2 or not isinstance(out_dims[0], str)
            or (vocab_size and out_dims[1] != vocab_size)):
        raise ExportError(f"{source}: output {OUTPUT_NAME!r} is {onnx.TensorProto.DataType.Name(out.elem_type)}"
                          f"{out_dims}; expected FLOAT[batch, {vocab_size or 'V'}]")
    opset = max((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), default=0)
    if opset < OPSET:
        raise ExportError(f"{source}: opset {opset}; expected {OPSET} or newer")


def _dims(tensor_type: onnx.TypeProto.Tensor) -> list[Any]:
    return [d.dim_value if d.HasField("dim_value") else (d.dim_param or "?") for d in tensor_type.shape.dim]


def _all_tensors(model: onnx.ModelProto) -> Iterator[onnx.TensorProto]:
    yield from model.graph.initializer
    for node in model.graph.node:
        for attr in node.attribute:
            if attr.HasField("t"):
                yield attr.t


@contextlib.contextmanager
def _quiet_exporter() -> Iterator[None]:
    """Silence the exporter's progress prints, its torchvision notices and deprecation chatter."""
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.setLevel(level)


def first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0][:300] if lines else type(exc).__name__
