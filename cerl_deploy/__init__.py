"""cerl-deploy: behavior trees whose condition nodes are answered by a compact learned classifier.

This package is the runtime. It never imports torch: training lives in ``training`` and the
ONNX exporters in ``exporters``, both behind the ``[train]`` extra. Its root modules need only
the base install (numpy, onnxruntime, py_trees, click); above them, imports pointing down only:
``cerl_deploy.experts`` (oracle, noisy oracle, VLM: ``[vlm]``), ``cerl_deploy.tasks`` (one folder
per task, the registry, the episode harness: ``[tasks]``) and ``cerl_deploy.cli``.

The deployment API (``Runtime``, ``Decision``, ``ConditionModel``, ``SessionSettings``, ...) is
imported on first use, so ``import cerl_deploy`` stays light (onnxruntime loads only when needed)::

    from cerl_deploy import Runtime
    rt = Runtime.load("pickup.cerl")
    action = rt.act(image)
"""

from typing import Any

from cerl_deploy.errors import CerlError
from cerl_deploy.tree import Node, TreeSpec
from cerl_deploy.executor import Executor, TickResult, Visit

__version__ = "0.1.0"

MAX_IMAGE_SIZE = 2048
"""Largest image side anything here allocates for (an env's frame, a model's ``cerl.image_size``):
a 2048x2048 RGB frame is 12 MiB; the paper's models take 128. Sizes read from files and options
are checked against it before any allocation."""

_LAZY = {
    "Runtime": "cerl_deploy.runtime",
    "Decision": "cerl_deploy.decision",
    "TickLatency": "cerl_deploy.decision",
    "ConditionModel": "cerl_deploy.condition_model",
    "ModelMetadata": "cerl_deploy.condition_model",
    "SessionSettings": "cerl_deploy.condition_model",
    "ModelError": "cerl_deploy.condition_model",
    "ImageError": "cerl_deploy.condition_model",
    "RerunLogger": "cerl_deploy.rerun_log",
    "ChromeTrace": "cerl_deploy.trace",
    "ProbeError": "cerl_deploy.probe",
    "ProbeReport": "cerl_deploy.probe",
    "ProbeWarning": "cerl_deploy.probe",
}

__all__ = ["CerlError", "Executor", "Node", "TickResult", "TreeSpec", "Visit", "__version__", *_LAZY]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'cerl_deploy' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
