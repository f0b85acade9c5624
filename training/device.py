"""Which torch device a run trains on: ``--device auto|cpu|cuda[:N]``.

``auto`` takes the first CUDA GPU when torch sees one, else the CPU. The model and every batch
live on that device; the envs, the tree executors and the buffers stay in numpy on the host, so
tensors cross at the env boundary only (observations go in, decisions and values come out).
"""

from __future__ import annotations

import itertools
import re

import torch

from cerl_deploy.errors import CerlError

DEVICE_PATTERN = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")


def resolve_device(name: str) -> torch.device:
    """``auto``/``cpu``/``cuda``/``cuda:N`` -> a usable :class:`torch.device`, or a one-line :class:`CerlError`."""
    if not DEVICE_PATTERN.match(name or ""):
        raise CerlError(f"--device must be auto, cpu, cuda or cuda:N, got {name!r}")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            build = "a CPU-only build" if torch.version.cuda is None else f"built for CUDA {torch.version.cuda}, no GPU visible"
            raise CerlError(f"--device {name}: CUDA is not available to this torch ({torch.__version__}, {build}); "
                            "use --device cpu, or install a CUDA build of torch")
        count = torch.cuda.device_count()
        if device.index is not None and device.index >= count:
            raise CerlError(f"--device {name}: this machine has {count} CUDA device(s) (cuda:0 to cuda:{count - 1})")
    return device


def device_of(module: torch.nn.Module) -> torch.device:
    """Where a module's weights are (the CPU for one without any): batches are moved there."""
    for tensor in itertools.chain(module.parameters(), module.buffers()):
        return tensor.device
    return torch.device("cpu")
