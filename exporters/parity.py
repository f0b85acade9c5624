"""Does the exported graph compute what the torch model computes? And how close is int8 to fp32?

Parity (the export gate): on real observations, the largest absolute difference of p(true)
between onnxruntime and torch must be at most ``atol`` (1e-5) and every greedy decision
(``p >= 0.5``, the runtime's rule) must be identical. The graph is run once with a batch of one
and then in larger batches, so the dynamic batch axis is exercised too.

The torch side runs on the CPU by default; ``device`` (``cerl-export --device``) runs it on a GPU
instead, with TF32 off (cuDNN's default TF32 convolutions differ from fp32 by about 1e-3, which is
the GPU's rounding, not the export's). The onnxruntime side stays on the CPU provider, the one a
bundle runs on by default.
"""

from __future__ import annotations

import contextlib
import copy
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import onnxruntime as ort
import torch

from cerl_deploy.executor import DEFAULT_THRESHOLD, decisions
from exporters.onnx_export import INPUT_NAME, ExportError, first_line
from training.device import device_of
from training.model import ConditionClassifier

THRESHOLD = DEFAULT_THRESHOLD
"""The runtime's default greedy rule (:func:`cerl_deploy.executor.decisions`): p(true) >= 0.5."""
PARITY_ATOL = 1e-5


def session(model: str | Path | bytes, *, threads: int = 1, optimize: bool = True) -> ort.InferenceSession:
    """A CPU session set up like the runtime's tick-at-a-time default (no spinning threads).

    ``optimize=False`` turns every graph optimisation off: a QDQ model then runs as written
    (QuantizeLinear -> DequantizeLinear -> float Conv/Gemm), the reference semantics of its
    quantization, instead of fused integer kernels whose arithmetic depends on the CPU.
    """
    options = ort.SessionOptions()
    if not optimize:
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    source = "<onnx bytes>" if isinstance(model, (bytes, bytearray)) else str(model)
    try:
        return ort.InferenceSession(model if isinstance(model, (bytes, bytearray)) else str(model),
                                    sess_options=options, providers=["CPUExecutionProvider"])
    except Exception as exc:
        raise ExportError(f"{source}: onnxruntime cannot load it ({first_line(exc)})") from None


def onnx_probs(sess: ort.InferenceSession, images: np.ndarray, batch_size: int = 64) -> np.ndarray:
    """p(true) ``[N, V]`` from an onnxruntime session: image 0 alone, then batches of ``batch_size``."""
    images = np.ascontiguousarray(images, dtype=np.uint8)
    spans = [(0, 1)] + [(s, min(s + batch_size, len(images))) for s in range(1, len(images), batch_size)]
    out = []
    for start, stop in spans:
        if start >= len(images):
            break
        try:
            out.append(sess.run(None, {INPUT_NAME: images[start:stop]})[0])
        except Exception as exc:
            raise ExportError(f"onnxruntime failed on a batch of {stop - start}: {first_line(exc)}") from None
    return np.concatenate(out, axis=0)


@torch.no_grad()
def torch_probs(model: ConditionClassifier, images: np.ndarray, batch_size: int = 64,
                device: torch.device | str = "cpu") -> np.ndarray:
    """p(true) ``[N, V]`` from the torch model on ``device`` (a copy goes there; ``model`` stays put)."""
    device = torch.device(device)
    on_device = model if device == device_of(model) else copy.deepcopy(model).to(device)
    on_device.eval()
    with _exact_fp32(device):
        out = [on_device.probs(torch.from_numpy(np.ascontiguousarray(images[s:s + batch_size])).to(device))
               .float().cpu().numpy() for s in range(0, len(images), batch_size)]
    return np.concatenate(out, axis=0)


@contextlib.contextmanager
def _exact_fp32(device: torch.device):
    """TF32 off on CUDA for the block: the reference must be fp32 arithmetic."""
    if device.type != "cuda":
        yield
        return
    before = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = before


def agreement(reference: np.ndarray, candidate: np.ndarray, threshold: float = THRESHOLD) -> tuple[float, int, int]:
    """(fraction, agreeing, total) of identical greedy decisions over every (image, query) pair."""
    same = decisions(reference, threshold) == decisions(candidate, threshold)
    return float(same.mean()) if same.size else 1.0, int(same.sum()), int(same.size)


def accuracy(probs: np.ndarray, labels: np.ndarray, mask: np.ndarray | None = None,
             threshold: float = THRESHOLD) -> tuple[float | None, int]:
    """(accuracy, number of labels) of greedy decisions against expert labels (where ``mask``)."""
    mask = np.ones_like(labels, dtype=bool) if mask is None else mask
    n = int(mask.sum())
    if n == 0:
        return None, 0
    right = (decisions(probs, threshold) == labels.astype(bool)) & mask
    return float(right.sum() / n), n


@dataclass
class ParityReport:
    samples: int
    pairs: int
    max_abs_diff: float
    decision_agreement: float
    agreeing: int
    atol: float

    @property
    def passed(self) -> bool:
        return self.max_abs_diff <= self.atol and self.agreeing == self.pairs

    near_threshold: int = 0
    """Flipped decisions whose torch p(true) lies within ``atol`` of the threshold (ties)."""
    torch_device: str = "cpu"
    """Where the torch reference ran."""
    reference: str = "torch"
    """What the ONNX model was compared with (torch, or the model before the resize was put in front)."""

    def line(self) -> str:
        where = "" if self.torch_device == "cpu" else f" ({self.torch_device})"
        ref = "p_torch" if self.reference == "torch" else "p_ref"
        text = (f"parity vs {self.reference}{where} on {self.samples} observations: max |p_onnx - {ref}| "
                f"{self.max_abs_diff:.2e} "
                f"(limit {self.atol:.0e}), greedy decisions identical {100 * self.decision_agreement:.2f}% "
                f"({self.agreeing}/{self.pairs})")
        if self.near_threshold:
            text += (f"; {self.near_threshold} of the {self.pairs - self.agreeing} flipped decisions have "
                     f"|p - {THRESHOLD}| <= {self.atol:.0e} (ties at the threshold)")
        return text

    def to_dict(self) -> dict:
        return {**asdict(self), "passed": self.passed}


def check_parity(model: ConditionClassifier, onnx_model: str | Path | bytes, images: np.ndarray, *,
                 atol: float = PARITY_ATOL, batch_size: int = 64, torch_images: np.ndarray | None = None,
                 device: torch.device | str = "cpu") -> ParityReport:
    """Compare onnxruntime on ``images`` against torch (on ``device``) on ``torch_images`` (default:
    the same images; the area-resized frames for a graph that resizes itself); the caller decides
    what failing means."""
    if len(images) == 0:
        raise ExportError("parity needs at least one observation")
    reference = torch_probs(model, images if torch_images is None else torch_images, batch_size, device)
    got = onnx_probs(session(onnx_model), images, batch_size)
    return compare_probs(reference, got, atol, torch_device=str(torch.device(device)))


def compare_probs(reference: np.ndarray, got: np.ndarray, atol: float = PARITY_ATOL, *,
                  reference_name: str = "torch", torch_device: str = "cpu") -> ParityReport:
    """The parity figures of ``got`` against ``reference`` (both ``[N, V]`` p(true))."""
    if got.shape != reference.shape or got.dtype != np.float32:
        raise ExportError(f"the ONNX model returned {got.dtype}{list(got.shape)}, torch {list(reference.shape)}")
    frac, agreeing, pairs = agreement(reference, got)
    diff = float(np.abs(got.astype(np.float64) - reference.astype(np.float64)).max())
    if not np.isfinite(got).all():
        diff = float("inf")
    flipped = decisions(reference) != decisions(got)
    near = int((flipped & (np.abs(reference - THRESHOLD) <= atol)).sum())
    return ParityReport(samples=len(got), pairs=pairs, max_abs_diff=diff, decision_agreement=frac,
                        agreeing=agreeing, atol=atol, near_threshold=near, torch_device=torch_device,
                        reference=reference_name)


def single_image_latency(models: Sequence[str | Path | bytes], images: np.ndarray, *, threads: int = 1,
                         repeats: int = 300, warmup: int = 20) -> list[float]:
    """Median milliseconds per single-image ``session.run`` for each model, measured side by side.

    The calls are interleaved (model A, model B, A, B, ...) on the same images, so a change in
    machine load affects every model alike.
    """
    sessions = [session(m, threads=threads) for m in models]
    batch = [np.ascontiguousarray(images[i % len(images)][None]) for i in range(max(repeats, 1))]
    for sess in sessions:
        for i in range(warmup):
            sess.run(None, {INPUT_NAME: batch[i % len(batch)]})
    times: list[list[float]] = [[] for _ in sessions]
    for i in range(repeats):
        feed = {INPUT_NAME: batch[i]}
        for j, sess in enumerate(sessions):
            t0 = time.perf_counter()
            sess.run(None, feed)
            times[j].append(time.perf_counter() - t0)
    return [float(np.median(t)) * 1e3 for t in times]
