"""Compute settings: bf16 autocast for gradient steps, and single-threaded small-batch inference.

Measured on this project's 2-core Xeon: a training step of the Table-3 network at batch 256 went
from about 2.3 s (fp32) to 0.7 s with bf16 autocast and channels_last weights. At batch 1, bf16
was slower than fp32, and two intra-op threads were 40x slower than one while the other core was
busy (OpenMP threads spin and wait for each other): rollouts and evaluation run on one thread.
"""

from __future__ import annotations

import contextlib
import os
from functools import lru_cache
from pathlib import Path

import torch

from training.model import ConditionClassifier

PRECISIONS = ("auto", "bf16", "fp32")
DISTINCT_WINDOWS_SWITCH = "CERL_DISTINCT_WINDOWS"
"""Set to ``0``, training runs Table 3's convolutions on whole images (the float order of versions
before the distinct windows, for reproducing their runs digit for digit)."""


@lru_cache(maxsize=1)
def cpu_has_native_bf16() -> bool:
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_precision(precision: str, device: torch.device | None = None) -> str:
    """``auto`` -> ``bf16`` where the device runs it natively (a CPU with AMX or AVX512-BF16, a CUDA
    GPU that supports bf16), else ``fp32``."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "auto":
        if device is not None and device.type == "cuda":
            return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
        return "bf16" if cpu_has_native_bf16() else "fp32"
    return precision


def autocast(precision: str, device_type: str = "cpu") -> contextlib.AbstractContextManager:
    """The autocast context for a resolved precision on ``device_type`` (a no-op for fp32)."""
    if precision == "bf16":
        return torch.autocast(device_type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


@contextlib.contextmanager
def inference_threads(n: int = 1):
    """Run small-batch forwards on ``n`` intra-op threads, restoring the setting afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def prepare_model(model: ConditionClassifier, device: torch.device | None = None) -> ConditionClassifier:
    """On ``device`` (default: where it is), with channels_last conv weights: the layout oneDNN's
    (and cuDNN's) fast conv kernels want, and Table 3's convolutions run once per distinct window
    (``ConditionClassifier.distinct_windows``) unless the environment sets ``CERL_DISTINCT_WINDOWS=0``."""
    model.distinct_windows = os.environ.get(DISTINCT_WINDOWS_SWITCH) != "0"
    return model.to(device, memory_format=torch.channels_last)
