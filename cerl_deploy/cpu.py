"""What CPU this is, as far as int8 inference cares: model name and the dot-product features.

int8 results depend on the CPU: onnxruntime's x86 u8s8 kernels use VPMADDUBSW where the CPU
lacks VNNI, and its 16-bit intermediate sums saturate unless the weights use 7 bits
(``reduce_range``). So an int8 model records the CPU it was calibrated and checked on, and the
runtime reports the CPU it is checked on again at load time (:mod:`cerl_deploy.probe`).

Only the standard library: ``/proc/cpuinfo`` on Linux, ``sysctl`` on macOS, ``platform`` elsewhere.
"""

from __future__ import annotations

import functools
import platform
import subprocess
from pathlib import Path

INT8_FEATURES = ("avx2", "avx512f", "avx512bw", "avx512_vnni", "avx_vnni", "amx_int8", "amx_bf16",
                 "asimddp", "i8mm", "sve")
"""The instruction-set flags (Linux spelling) that decide which int8 kernels onnxruntime runs."""


@functools.lru_cache(maxsize=1)
def cpu_info() -> dict[str, object]:
    """``{"model": str, "machine": str, "features": [...]}``: the int8-relevant flags present."""
    model, flags = _linux_cpuinfo()
    if not model and platform.system() == "Darwin":
        model = _sysctl("machdep.cpu.brand_string")
        flags |= {f.lower() for f in _sysctl("machdep.cpu.features").split()}
        if _sysctl("hw.optional.arm.FEAT_DotProd") == "1":
            flags.add("asimddp")
        if _sysctl("hw.optional.arm.FEAT_I8MM") == "1":
            flags.add("i8mm")
    return {"model": model or platform.processor() or "unknown", "machine": platform.machine(),
            "features": [f for f in INT8_FEATURES if f in flags]}


def describe_cpu(info: dict | None = None) -> str:
    """One line, e.g. ``AMD EPYC (x86_64: avx2; no VNNI)``."""
    info = cpu_info() if info is None else info
    features = [str(f) for f in info.get("features", [])]  # type: ignore[union-attr]
    shown = ", ".join(features) or "no int8 dot-product features"
    if str(info.get("machine", "")) in ("x86_64", "AMD64") and not has_int8_dot(info):
        shown += "; no VNNI"
    return f"{info.get('model', 'unknown')} ({info.get('machine', '?')}: {shown})"


def has_int8_dot(info: dict | None = None) -> bool:
    """Whether the CPU has a non-saturating int8 dot product (VNNI, AMX or ARM's dot product)."""
    info = cpu_info() if info is None else info
    features = set(info.get("features", []))  # type: ignore[arg-type]
    return bool(features & {"avx512_vnni", "avx_vnni", "amx_int8", "asimddp"})


def _linux_cpuinfo() -> tuple[str, set[str]]:
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return "", set()
    model, flags = "", set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key in ("model name", "hardware", "cpu model") and not model:
            model = value.strip()
        elif key in ("flags", "features") and not flags:
            flags = set(value.split())
        if model and flags:
            break
    return model, flags


def _sysctl(name: str) -> str:
    try:
        out = subprocess.run(["sysctl", "-n", name], capture_output=True, text=True, timeout=2)
    except (OSError, subprocess.SubprocessError):
        return ""
    return out.stdout.strip() if out.returncode == 0 else ""


__all__ = ["INT8_FEATURES", "cpu_info", "describe_cpu", "has_int8_dot"]
