"""int8: static QDQ quantization of the exported fp32 graph, calibrated on real observations.

``quant_pre_process`` (shape inference and graph cleanup) then ``quantize_static`` in QDQ format
with signed 8-bit weights (per output channel) and activations, MinMax calibration. By default
only the image encoder is quantized: both Conv layers (with their ReLUs folded in) and the big
Gemm (the 102400 x 64 Linear that holds 99% of the weights at 128x128). The query heads (tiny
MatMuls), the softmax and the output stay fp32: they cost nothing, and quantizing the softmax
output would round p(true) to steps of 1/255 right where the 0.5 threshold sits. (Dynamic
quantization is not offered: it turns Conv into ConvInteger, which measured about 3x slower
than fp32 here.)

Weights use 7 bits by default (``reduce_range``): on x86 CPUs without VNNI, onnxruntime's u8s8
kernels multiply with VPMADDUBSW, which adds pairs of u8 x s8 products into 16-bit lanes that
saturate (255 * 127 * 2 > 32767); with 7-bit weights (255 * 63 * 2 < 32767) they cannot. Measured
on an AMD EPYC (AVX2, no VNNI) on the demo model: 73.7% decision agreement with fp32 with 8-bit
weights, 100% with 7-bit ones. On VNNI, AMX and ARM dot-product CPUs the kernels do not saturate
and 7-bit weights cost a little precision, so one default is faithful on all of them; a model made
with ``reduce_range=False`` is faithful only where the CPU has an int8 dot product.

The quantized file keeps the cerl metadata with ``cerl.precision = "int8"`` and adds
``cerl.quantization``: JSON with the configuration, the CPU it was calibrated on and (once
:func:`record_check` ran) the CPU and figures of the agreement check.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import tempfile
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from exporters.onnx_export import (INPUT_NAME, META_PREFIX, ExportError, first_line, check_onnx, load_onnx,
                                   save_onnx, set_metadata, utc_now)
from cerl_deploy.cpu import describe_cpu
from cerl_deploy.probe import this_cpu
from exporters.parity import accuracy, agreement, onnx_probs, session, single_image_latency

DEFAULT_OP_TYPES = ("Conv", "Relu", "Gemm")
QUANT_KEY = META_PREFIX + "quantization"


@dataclass(frozen=True)
class QuantConfig:
    per_channel: bool = True
    """One weight scale per output channel (else one per tensor)."""
    reduce_range: bool = True
    """7-bit weights: no 16-bit saturation in the u8s8 kernels of x86 CPUs without VNNI."""
    op_types: tuple[str, ...] | None = DEFAULT_OP_TYPES
    """Node types to quantize; ``None`` quantizes every type the quantizer supports."""
    calibration_batch: int = 16
    """Images per calibration batch."""

    def describe(self) -> str:
        ops = ", ".join(self.op_types) if self.op_types else "all supported ops"
        bits = "7-bit (reduce_range)" if self.reduce_range else "8-bit"
        return (f"static QDQ, s8 {bits} weights {'per-channel' if self.per_channel else 'per-tensor'}, "
                f"s8 activations, MinMax; {ops}")

    def to_dict(self) -> dict:
        return {"description": self.describe(), "per_channel": self.per_channel, "reduce_range": self.reduce_range,
                "op_types": list(self.op_types) if self.op_types else None}


def quantize_int8(fp32_path: str | Path, out_path: str | Path, calibration_images: np.ndarray, *,
                  config: QuantConfig = QuantConfig(), image_size: int | None = None,
                  vocab_size: int | None = None) -> None:
    """Write the int8 model to ``out_path`` (one checked file, written atomically)."""
    from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType,
                                          quantize_static)
    from onnxruntime.quantization.shape_inference import quant_pre_process

    if len(calibration_images) == 0:
        raise ExportError("int8 calibration needs at least one observation")
    out_path = Path(out_path)
    fp32 = load_onnx(fp32_path)
    metadata = {p.key: p.value for p in fp32.metadata_props if p.key.startswith(META_PREFIX)}
    images = np.ascontiguousarray(calibration_images, dtype=np.uint8)
    step = max(1, config.calibration_batch)

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._batches = iter([{INPUT_NAME: images[s:s + step]} for s in range(0, len(images), step)])

        def get_next(self):
            return next(self._batches, None)

    out_path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out_path.parent, prefix=f".{out_path.name}.") as tmpdir:
        pre, raw, final = (Path(tmpdir) / n for n in ("pre.onnx", "raw.onnx", "final.onnx"))
        try:
            with _quiet():
                quant_pre_process(str(fp32_path), str(pre))
                quantize_static(
                    str(pre), str(raw), Reader(), quant_format=QuantFormat.QDQ,
                    op_types_to_quantize=list(config.op_types) if config.op_types else None,
                    per_channel=config.per_channel, reduce_range=config.reduce_range,
                    activation_type=QuantType.QInt8, weight_type=QuantType.QInt8,
                    calibrate_method=CalibrationMethod.MinMax, use_external_data_format=False,
                    extra_options={"ActivationSymmetric": False, "WeightSymmetric": True},
                )
        except ExportError:
            raise
        except Exception as exc:
            raise ExportError(f"{out_path}: int8 quantization failed: {first_line(exc)}") from None
        model = load_onnx(raw, source=str(out_path))
        quantization = {"config": config.to_dict(), "calibration_samples": len(images), "calibrated_on": this_cpu()}
        set_metadata(model, {**metadata, META_PREFIX + "precision": "int8", META_PREFIX + "export_time": utc_now(),
                             QUANT_KEY: json.dumps(quantization, sort_keys=True)})
        save_onnx(model, final)
        check_onnx(final, image_size=image_size, vocab_size=vocab_size)
        os.replace(final, out_path)


def record_check(path: str | Path, report: "QuantReport") -> dict:
    """Add the agreement check (figures and this CPU) to ``cerl.quantization``; returns the record."""
    model = load_onnx(path)
    record = read_quantization(model)
    record["checked_on"] = this_cpu()
    record["check"] = {"samples": report.samples, "pairs": report.pairs, "agreement_vs_fp32": report.agreement_vs_fp32,
                       "kernel_agreement": report.kernel_agreement}
    set_metadata(model, {QUANT_KEY: json.dumps(record, sort_keys=True)})
    save_onnx(model, path)
    return record


def read_quantization(model) -> dict:
    """The ``cerl.quantization`` record of an int8 model (a path or an ``onnx.ModelProto``)."""
    meta = {p.key: p.value for p in (model if hasattr(model, "metadata_props") else load_onnx(model)).metadata_props}
    return json.loads(meta.get(QUANT_KEY, "{}"))


@dataclass
class QuantReport:
    """int8 against fp32 (decisions) and against the expert (accuracy), plus single-image speed."""

    config: str
    calibration_samples: int
    samples: int
    pairs: int
    agreement_vs_fp32: float
    agreeing: int
    max_abs_diff: float
    kernel_agreement: float
    """The int8 kernels' decisions against the model's own QDQ reference (no graph optimisation,
    fp32 arithmetic): below 100% means this CPU's integer kernels deviate (saturate)."""
    kernel_max_abs_diff: float
    labels: int
    accuracy_int8: float | None
    accuracy_fp32: float | None
    fp32_ms: float | None = None
    int8_ms: float | None = None
    threads: int = 1
    repeats: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def speedup(self) -> float | None:
        if self.fp32_ms is None or not self.int8_ms:
            return None
        return self.fp32_ms / self.int8_ms

    def lines(self) -> list[str]:
        out = [f"int8 vs fp32 on {self.samples} held-out observations: decision agreement "
               f"{100 * self.agreement_vs_fp32:.2f}% ({self.agreeing}/{self.pairs}), "
               f"max |p_int8 - p_fp32| {self.max_abs_diff:.4f}",
               f"int8 kernels vs the QDQ reference on {describe_cpu()}: decision agreement "
               f"{100 * self.kernel_agreement:.2f}%, max |dp| {self.kernel_max_abs_diff:.4f}"]
        if self.accuracy_int8 is not None:
            out.append(f"accuracy vs expert labels ({self.labels} labels): int8 {100 * self.accuracy_int8:.2f}%, "
                       f"fp32 {100 * self.accuracy_fp32:.2f}%")
        else:
            out.append("accuracy vs expert labels: no labels for these observations")
        if self.speedup is not None:
            out.append(f"speed, one image per call, {self.threads} thread{'s' if self.threads != 1 else ''} "
                       f"(median of {self.repeats}, interleaved): fp32 {self.fp32_ms:.3f} ms, "
                       f"int8 {self.int8_ms:.3f} ms -> {self.speedup:.2f}x")
        return out

    def to_dict(self) -> dict:
        return {**asdict(self), "speedup": self.speedup}


def evaluate_int8(fp32: str | Path | bytes, int8: str | Path | bytes, images: np.ndarray, labels: np.ndarray,
                  mask: np.ndarray, *, config: QuantConfig = QuantConfig(), calibration_samples: int = 0,
                  bench_repeats: int = 300, threads: int = 1) -> QuantReport:
    p32 = onnx_probs(session(fp32), images)
    p8 = onnx_probs(session(int8), images)
    reference = onnx_probs(session(int8, optimize=False), images)
    frac, agreeing, pairs = agreement(p32, p8)
    acc8, n = accuracy(p8, labels, mask)
    acc32, _ = accuracy(p32, labels, mask)
    report = QuantReport(config=config.describe(), calibration_samples=calibration_samples, samples=len(images),
                         pairs=pairs, agreement_vs_fp32=frac, agreeing=agreeing,
                         max_abs_diff=float(np.abs(p8 - p32).max()), kernel_agreement=agreement(reference, p8)[0],
                         kernel_max_abs_diff=float(np.abs(p8 - reference).max()), labels=n, accuracy_int8=acc8,
                         accuracy_fp32=acc32, threads=threads, repeats=bench_repeats)
    if bench_repeats > 0:
        report.fp32_ms, report.int8_ms = single_image_latency([fp32, int8], images, threads=threads,
                                                              repeats=bench_repeats)
    return report


def op_histogram(path: str | Path) -> dict[str, int]:
    """Node types of a model and how often they occur (to see what got quantized)."""
    counts: dict[str, int] = {}
    for node in load_onnx(path).graph.node:
        counts[node.op_type] = counts.get(node.op_type, 0) + 1
    return counts


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            yield
    finally:
        root.setLevel(level)


__all__ = ["DEFAULT_OP_TYPES", "QUANT_KEY", "QuantConfig", "QuantReport", "evaluate_int8", "op_histogram",
           "quantize_int8", "read_quantization", "record_check"]
