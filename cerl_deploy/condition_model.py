"""The ONNX condition classifier at run time: one ``onnxruntime`` session, p(true) for every query.

The exporter (``cerl-export``) writes a graph with one input and one output::

    images  uint8   [batch, H, W, 3]   raw RGB frames (scaling happens inside the graph)
    probs   float32 [batch, V]         p(true) of every vocabulary query, column = query position

and string metadata (``InferenceSession.get_modelmeta().custom_metadata_map``):

| key | value |
|---|---|
| ``cerl.format_version`` | ``"1"`` (required) |
| ``cerl.vocabulary`` | JSON list of the query strings; position = column of ``probs`` (required) |
| ``cerl.image_size`` | side of the square input (required) |
| ``cerl.task`` | built-in task name the model was trained on (``""`` if none) |
| ``cerl.tree_sha256`` | :attr:`TreeSpec.sha256` of the training tree |
| ``cerl.method``, ``cerl.parameter_count``, ``cerl.package_version``, ``cerl.export_time`` | provenance |
| ``cerl.precision`` | ``"fp32"`` or ``"int8"`` |
| ``cerl.resize`` | absent, or ``{"method": "area", "from": [H, W], "to": [S, S]}``: the graph takes H x W frames and resizes them itself (:class:`cerl_deploy.frames.GraphResize`) |

:class:`ConditionModel` loads such a graph (from a path or bytes), validates its signature and
metadata, runs it once (warm-up, and a check that ``probs`` has one column per query) and then
answers :meth:`~ConditionModel.probs`. :class:`SessionSettings` holds the onnxruntime options;
the defaults are tuned for one tick at a time (see its docstring).
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import onnxruntime as ort

from cerl_deploy import MAX_IMAGE_SIZE, safe_json
from cerl_deploy.bundle import check_vocabulary
from cerl_deploy.errors import CerlError
from cerl_deploy.frames import GraphResize, resize_frames

FORMAT_VERSION = "1"
META_PREFIX = "cerl."
REQUIRED_METADATA = ("format_version", "vocabulary", "image_size")
INPUT_NAME = "images"
OUTPUT_NAME = "probs"
SPILL_BYTES = 1 << 20
"""Models from bytes at least this large are loaded through a temporary file (less resident memory)."""

_OPT_LEVELS = {
    "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
}


class ModelError(CerlError):
    """An ONNX file that is missing, corrupt, lacks the cerl metadata or has the wrong signature."""


class ImageError(CerlError):
    """An image the model cannot take: not a uint8 array of the model's shape."""


class ProviderError(CerlError):
    """An onnxruntime execution provider that this install or this machine cannot run."""


PROVIDERS = {
    "cpu": ("CPUExecutionProvider",),
    # nodes the CUDA provider lacks kernels for run on the CPU provider, as onnxruntime intends
    "cuda": ("CUDAExecutionProvider", "CPUExecutionProvider"),
}
"""``SessionSettings.provider`` -> the onnxruntime provider list a session is created with."""


@dataclass(frozen=True)
class SessionSettings:
    """onnxruntime options. The defaults suit a single tick at a time on a CPU:

    - ``threads=1``: the condition classifier is small; one intra-op thread avoids waking a pool
      for every call (measured faster per tick than all cores for the Table 3 network at 128x128
      on a 2-core machine, see ``cerl-bench``). ``0`` means onnxruntime's default, one thread per
      physical core; use it (or a larger number) for big batches.
    - ``spinning=False``: pool threads do not busy-wait after a run (they otherwise burn a core
      between ticks and slow down the env and the tree on the same machine).
    - ``optimization="all"``: every graph optimisation (constant folding, fusions, layout).
    - sequential execution (the graph is a chain, inter-op parallelism buys nothing).

    - ``provider="cpu"``: onnxruntime's CPUExecutionProvider. ``"cuda"`` runs the graph with the
      CUDAExecutionProvider (nodes it has no kernel for fall back to the CPU), which is only in the
      separate ``onnxruntime-gpu`` wheel: ``pip uninstall onnxruntime && pip install onnxruntime-gpu``
      (the two wheels install the same ``onnxruntime`` module, so only one of them may be present).
      A provider that is not available is a one-line :class:`ProviderError` naming the available ones.
      ``providers`` (an onnxruntime provider list) overrides ``provider`` when given.

    Override any of them, e.g. ``SessionSettings(threads=0)``, pass extra session config entries
    in ``config`` (``{"session.intra_op.allow_spinning": "1"}``), or give a ready
    ``onnxruntime.SessionOptions`` as ``options`` to take full control.
    """

    threads: int = 1
    spinning: bool = False
    optimization: str = "all"
    inter_op_threads: int = 1
    providers: tuple[str, ...] | None = None  # None: PROVIDERS[provider]
    provider: str = "cpu"
    config: Mapping[str, str] = field(default_factory=dict)
    options: Any = None  # an onnxruntime.SessionOptions used as is (the fields above are then ignored)
    log_severity: int = 3  # onnxruntime's own logging: errors only

    def __post_init__(self) -> None:
        if self.optimization not in _OPT_LEVELS:
            raise CerlError(f"unknown graph optimization level {self.optimization!r}; "
                            f"expected one of {', '.join(_OPT_LEVELS)}")
        if self.threads < 0 or self.inter_op_threads < 0:
            raise CerlError(f"thread counts must be >= 0, got threads={self.threads}")
        if self.provider not in PROVIDERS:
            raise CerlError(f"unknown execution provider {self.provider!r}; expected one of {', '.join(PROVIDERS)}")

    @property
    def execution_providers(self) -> tuple[str, ...]:
        """The onnxruntime provider list sessions are created with."""
        return tuple(self.providers) if self.providers is not None else PROVIDERS[self.provider]

    def with_(self, **changes: Any) -> "SessionSettings":
        return replace(self, **changes)

    def session_options(self) -> ort.SessionOptions:
        if self.options is not None:
            return self.options
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(self.threads)
        so.inter_op_num_threads = int(self.inter_op_threads)
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = _OPT_LEVELS[self.optimization]
        so.log_severity_level = int(self.log_severity)
        so.add_session_config_entry("session.intra_op.allow_spinning", "1" if self.spinning else "0")
        so.add_session_config_entry("session.inter_op.allow_spinning", "1" if self.spinning else "0")
        for key, value in self.config.items():
            so.add_session_config_entry(str(key), str(value))
        return so

    def describe(self) -> dict[str, Any]:
        if self.options is not None:
            return {"options": "custom onnxruntime.SessionOptions"}
        return {"threads": self.threads, "spinning": self.spinning, "optimization": self.optimization,
                "inter_op_threads": self.inter_op_threads, "providers": list(self.execution_providers),
                **dict(self.config)}


@dataclass(frozen=True)
class ModelMetadata:
    """The ``cerl.*`` metadata of an exported model, parsed."""

    format_version: str
    vocabulary: tuple[str, ...]
    image_size: int
    task: str = ""
    tree_sha256: str = ""
    method: str = ""
    parameter_count: int | None = None
    package_version: str = ""
    export_time: str = ""
    precision: str = "fp32"
    resize: GraphResize | None = None
    """The resize inside the graph (``cerl.resize``), if it has one."""
    raw: Mapping[str, str] = field(default_factory=dict)

    @classmethod
    def parse(cls, meta: Mapping[str, str], source: str) -> "ModelMetadata":
        missing = [k for k in REQUIRED_METADATA if META_PREFIX + k not in meta]
        if missing:
            keys = ", ".join(META_PREFIX + k for k in missing)
            hint = " (no cerl metadata at all: was it written by cerl-export?)" if not any(
                k.startswith(META_PREFIX) for k in meta) else ""
            raise ModelError(f"{source}: ONNX model lacks the metadata {keys}{hint}")
        get = lambda k, d="": str(meta.get(META_PREFIX + k, d))  # noqa: E731
        version = get("format_version")
        if version != FORMAT_VERSION:
            raise ModelError(f"{source}: cerl.format_version is {version!r}, this runtime reads {FORMAT_VERSION!r}")
        for key, value in meta.items():  # provenance is printed: no control characters, surrogates
            problem = safe_json.text_problem(str(key)) or (
                None if key == META_PREFIX + "vocabulary" else safe_json.text_problem(str(value)))
            if str(key).startswith(META_PREFIX) and problem:
                raise ModelError(f"{source}: metadata {str(key)[:60]!r} {problem}")
        try:
            vocabulary = safe_json.loads(get("vocabulary"))
        except json.JSONDecodeError as exc:
            raise ModelError(f"{source}: cerl.vocabulary is not valid JSON ({exc.msg})") from None
        check_vocabulary(vocabulary, f"{source}: cerl.vocabulary", ModelError)
        image_size = _bounded_int(get("image_size"), 1, MAX_IMAGE_SIZE)
        if image_size is None:
            raise ModelError(f"{source}: cerl.image_size must be an integer from 1 to {MAX_IMAGE_SIZE}, "
                             f"got {get('image_size')[:40]!r}")
        count = get("parameter_count")
        resize = None
        if META_PREFIX + "resize" in meta:
            try:
                resize = GraphResize.parse(get("resize"), f"{source}: cerl.resize", image_size)
            except CerlError as exc:
                raise ModelError(str(exc)) from None
        return cls(format_version=version, vocabulary=tuple(vocabulary), image_size=image_size,
                   task=get("task"), tree_sha256=get("tree_sha256"), method=get("method"),
                   parameter_count=_bounded_int(count, 0, 10**15),
                   package_version=get("package_version"), export_time=get("export_time"),
                   precision=get("precision", "fp32") or "fp32", resize=resize, raw=dict(meta))

    def to_dict(self) -> dict[str, Any]:
        return {"format_version": self.format_version, "vocabulary": list(self.vocabulary),
                "image_size": self.image_size, "task": self.task, "tree_sha256": self.tree_sha256,
                "method": self.method, "parameter_count": self.parameter_count,
                "package_version": self.package_version, "export_time": self.export_time,
                "precision": self.precision, **({"resize": self.resize.to_dict()} if self.resize else {})}


class ConditionModel:
    """An exported condition classifier: ``probs(images) -> [B, V]`` in one ``session.run``.

    ``run`` is the unchecked hot path (a C-contiguous uint8 batch of the right shape);
    ``probs`` checks its input first (see :meth:`check_images`).
    """

    def __init__(self, session: ort.InferenceSession, metadata: ModelMetadata, source: str,
                 settings: SessionSettings):
        self.session = session
        self.metadata = metadata
        self.source = source
        self.settings = settings
        self.vocabulary = metadata.vocabulary
        self.image_size = metadata.image_size
        self.graph_resize = metadata.resize
        """The resize inside the graph (``cerl-export --input-size``), or ``None``."""
        self.image_shape = (*metadata.resize.source, 3) if metadata.resize else (metadata.image_size, metadata.image_size, 3)
        """What the graph takes: ``(S, S, 3)``, or the camera's ``(H, W, 3)`` when it resizes itself."""
        self.input_name, self.output_name = _check_signature(session, metadata, source)
        self._outputs = [self.output_name]
        self._run = session.run
        self.resize = "none"
        """How :meth:`check_images` treats frames of another size: ``none`` (an :class:`ImageError`) or
        ``area`` (resized by :func:`cerl_deploy.frames.resize_image`, as in training). A graph that
        resizes itself (:attr:`graph_resize`) is fed as it is: the numpy resize is skipped."""

    # --- construction --------------------------------------------------------------------------
    @classmethod
    def load(cls, model: str | Path | bytes, *, settings: SessionSettings | None = None,
             source: str | None = None, warmup: bool = True) -> "ConditionModel":
        """Open an ONNX model from a path or from the bytes of one (e.g. out of a bundle)."""
        settings = settings or SessionSettings()
        if isinstance(model, (bytes, bytearray, memoryview)):
            source = source or "<onnx bytes>"
            if not len(model):
                raise ModelError(f"{source}: empty, not an ONNX model")
            session = _session_from_bytes(bytes(model), settings, source)
        else:
            source = source or str(model)
            path = Path(model)
            if not path.exists():
                raise ModelError(f"{source}: no such file")
            if path.is_dir():
                raise ModelError(f"{source}: is a directory, expected an ONNX file")
            try:
                with path.open("rb") as fh:
                    if not fh.read(1):
                        raise ModelError(f"{source}: empty file, not an ONNX model")
            except OSError as exc:
                raise ModelError(f"{source}: cannot read: {exc.strerror or exc}") from None
            session = _session(str(path), settings, source)
        metadata = ModelMetadata.parse(session.get_modelmeta().custom_metadata_map, source)
        model_ = cls(session, metadata, source, settings)
        if warmup:
            model_.warmup()
        return model_

    def warmup(self) -> None:
        """Run once on a blank image (the first run is slow) and check the output's shape."""
        try:
            out = self.run(np.zeros((1, *self.image_shape), np.uint8))
        except Exception as exc:
            raise ModelError(f"{self.source}: the model fails on a {self.image_shape} uint8 image "
                             f"({_first_line(exc)})") from None
        if out.shape != (1, len(self.vocabulary)) or out.dtype != np.float32:
            raise ModelError(f"{self.source}: 'probs' came out {out.dtype}{list(out.shape)} for one image; "
                             f"expected float32[1, {len(self.vocabulary)}] (one column per vocabulary query)")

    def frame_side(self) -> int:
        """The side of the square frames an env must render for this model: ``cerl.image_size``, or
        the input side of a graph that resizes itself (an env then renders at the camera's size)."""
        h, w, _ = self.image_shape
        if h != w:
            raise CerlError(f"{self.source}: the model takes {h}x{w} camera frames and the envs render square "
                            f"ones; export it without --input-size (or with a square one) to play an env")
        return h

    # --- inference -----------------------------------------------------------------------------
    def run(self, batch: np.ndarray) -> np.ndarray:
        """p(true) ``[B, V]`` for a checked uint8 batch ``[B, H, W, 3]`` (no checks: the hot path)."""
        return self._run(self._outputs, {self.input_name: batch})[0]

    def probs(self, images: np.ndarray | Sequence[np.ndarray]) -> np.ndarray:
        """p(true) ``[B, V]`` for one image ``[H, W, 3]`` (B = 1) or a batch ``[B, H, W, 3]``."""
        return self.run(self.check_images(images))

    def check_images(self, images: Any) -> np.ndarray:
        """The input as a C-contiguous uint8 batch ``[B, H, W, 3]``, or an :class:`ImageError`."""
        if type(images) is not np.ndarray:
            if isinstance(images, (list, tuple)) and images and all(isinstance(i, np.ndarray) for i in images):
                shapes = {(i.shape, i.dtype) for i in images}
                if len(shapes) != 1:
                    raise ImageError(f"images in a batch differ in shape or dtype: {sorted(map(str, shapes))}")
                images = np.stack(images)
            elif isinstance(images, np.ndarray):
                images = np.asarray(images)
            else:
                raise ImageError(f"expected a numpy uint8 image of shape {self.image_shape}, "
                                 f"got {type(images).__name__}")
        shape = images.shape
        if (self.resize != "none" and self.graph_resize is None and shape[-3:] != self.image_shape
                and images.dtype == np.uint8):
            images = resize_frames(images, self.image_size, self.resize)  # any HxW frame (cerl_deploy.frames)
            shape = images.shape
        if images.dtype != np.uint8 or not (
                (images.ndim == 3 and shape == self.image_shape)
                or (images.ndim == 4 and shape[1:] == self.image_shape and shape[0] > 0)):
            h, w, _ = self.image_shape
            raise ImageError(f"image of shape {tuple(shape)} and dtype {images.dtype}; the model takes uint8 "
                             f"RGB images of shape ({h}, {w}, 3), or batches (N, {h}, {w}, 3)")
        if images.ndim == 3:
            images = images[None]
        if not images.flags.c_contiguous:
            images = np.ascontiguousarray(images)
        return images

    def __repr__(self) -> str:
        resize = f", {self.graph_resize.line()}" if self.graph_resize else ""
        return (f"ConditionModel({self.source!r}, {len(self.vocabulary)} queries, "
                f"{self.image_size}x{self.image_size}{resize}, {self.metadata.precision})")


def check_provider(providers: Sequence[str]) -> None:
    """A one-line :class:`ProviderError` unless this onnxruntime build has the first of ``providers``.

    Without the check, onnxruntime only warns and runs on the CPU: a ``--provider cuda`` run would
    quietly measure the CPU.
    """
    available = ort.get_available_providers()
    wanted = providers[0] if providers else "CPUExecutionProvider"
    if wanted in available:
        return
    hint = (" (CUDA needs the separate onnxruntime-gpu wheel instead of onnxruntime: "
            "pip uninstall onnxruntime && pip install onnxruntime-gpu)" if wanted == "CUDAExecutionProvider" else "")
    raise ProviderError(f"execution provider {wanted} is not available in onnxruntime {ort.__version__}{hint}; "
                        f"available: {', '.join(available)}")


def _session(model: str | bytes, settings: SessionSettings, source: str) -> ort.InferenceSession:
    providers = list(settings.execution_providers)
    check_provider(providers)
    try:
        session = ort.InferenceSession(model, sess_options=settings.session_options(), providers=providers)
    except Exception as exc:  # onnxruntime raises its own pybind11 exception types
        raise ModelError(f"{source}: not a loadable ONNX model ({_first_line(exc)})") from None
    if providers[0] not in session.get_providers():  # the build has it, but it failed to start here
        raise ProviderError(f"{source}: {providers[0]} could not start on this machine (no GPU, or the CUDA and "
                            f"cuDNN libraries onnxruntime-gpu needs are missing); the session would run on "
                            f"{', '.join(session.get_providers())}")
    return session


def _session_from_bytes(data: bytes, settings: SessionSettings, source: str) -> ort.InferenceSession:
    """A session from in-memory bytes (a bundle's model), loaded through a temporary file.

    onnxruntime keeps its own reference to model bytes for the session's lifetime and, from a
    buffer, leaves more of the parsed model resident: for the Table 3 network (25 MiB) a session
    made from bytes holds about 50 MiB more than one made from a file. Small models, or a
    temporary folder that cannot be written, go the direct way.
    """
    if len(data) < SPILL_BYTES:
        return _session(data, settings, source)
    try:
        fd, tmp = tempfile.mkstemp(prefix="cerl-model-", suffix=".onnx")
    except OSError:
        return _session(data, settings, source)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        return _session(tmp, settings, source)
    except OSError:
        return _session(data, settings, source)
    finally:
        try:
            os.unlink(tmp)
        except OSError:
            pass


def _check_signature(session: ort.InferenceSession, metadata: ModelMetadata, source: str) -> tuple[str, str]:
    inputs, outputs = session.get_inputs(), session.get_outputs()
    if len(inputs) != 1:
        raise ModelError(f"{source}: expected one input ({INPUT_NAME!r} uint8[batch, H, W, 3]), "
                         f"the model has {len(inputs)}: {[i.name for i in inputs]}")
    inp = inputs[0]
    channels = inp.shape[3] if len(inp.shape) == 4 else None
    if inp.type != "tensor(uint8)" or len(inp.shape) != 4 or (isinstance(channels, int) and channels != 3):
        raise ModelError(f"{source}: input {inp.name!r} is {inp.type}{inp.shape}; expected tensor(uint8)[batch, H, W, 3]")
    side = metadata.image_size
    expected, key = (metadata.resize.source, "cerl.resize's 'from'") if metadata.resize else ((side, side), "cerl.image_size")
    for axis in (1, 2):
        if isinstance(inp.shape[axis], int) and inp.shape[axis] != expected[axis - 1]:
            raise ModelError(f"{source}: input {inp.name!r} has shape {inp.shape} but {key} is "
                             f"{list(expected) if metadata.resize else side}")
    by_name = {o.name: o for o in outputs}
    out = by_name.get(OUTPUT_NAME) or (outputs[0] if len(outputs) == 1 else None)
    if out is None:
        raise ModelError(f"{source}: no output named {OUTPUT_NAME!r}; outputs are {[o.name for o in outputs]}")
    if out.type != "tensor(float)" or len(out.shape) != 2:
        raise ModelError(f"{source}: output {out.name!r} is {out.type}{out.shape}; expected tensor(float)[batch, V]")
    if isinstance(out.shape[1], int) and out.shape[1] != len(metadata.vocabulary):
        raise ModelError(f"{source}: output {out.name!r} has {out.shape[1]} columns but cerl.vocabulary lists "
                         f"{len(metadata.vocabulary)} queries")
    return inp.name, out.name


def _bounded_int(text: str, low: int, high: int) -> int | None:
    """``text`` as an integer in ``[low, high]``, or None (checked by length before ``int()``:
    an integer string past the interpreter's digit limit raises in ``int()`` itself)."""
    text = text.strip()
    if not text.isascii() or not text.isdigit() or len(text) > len(str(high)):
        return None
    value = int(text)
    return value if low <= value <= high else None


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    line = text[0] if text else type(exc).__name__
    return line.replace("[ONNXRuntimeError] : ", "")[:300]
