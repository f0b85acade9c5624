"""cerl-deploy: behavior trees whose condition nodes are answered by a compact learned classifier.

This package is the runtime. It never imports torch: training lives in ``training`` and the
ONNX exporters in ``exporters``, both behind the ``[train]`` extra.
"""

from cerl_deploy.errors import CerlError
from cerl_deploy.tree import Node, TreeSpec
from cerl_deploy.executor import Executor, TickResult, Visit

__version__ = "0.1.0"

__all__ = ["CerlError", "Executor", "Node", "TickResult", "TreeSpec", "Visit", "__version__"]
