"""The optional extras of the install, and the one-line error that names the one missing.

The base install (``pip install cerl-deploy``) is the runtime: numpy, onnxruntime, py_trees, click.
Everything else is an extra; code that needs one calls :func:`require` before importing it, so a
user sees ``... pip install 'cerl-deploy[tasks]'`` instead of a traceback.
"""

from __future__ import annotations

import importlib.util
import sys

from cerl_deploy.errors import CerlError

EXTRAS: dict[str, tuple[str, ...]] = {
    "tasks": ("gymnasium", "minigrid", "PIL"),
    "vlm": ("httpx", "PIL"),
    "rerun": ("rerun",),
    "train": ("torch", "onnx", "onnxscript", "tqdm", "matplotlib", "gymnasium", "minigrid", "PIL"),
}
"""Extra -> the top-level modules it installs (import names, not distribution names)."""


class MissingExtra(CerlError, ImportError):
    """An optional dependency is not installed; the message names the extra that installs it."""


def missing_modules(extra: str) -> list[str]:
    """The modules of ``extra`` that cannot be imported here."""
    return [m for m in EXTRAS[extra] if _absent(m)]


def _absent(module: str) -> bool:
    if module in sys.modules:
        return sys.modules[module] is None  # a test may block a module by setting it to None
    try:
        return importlib.util.find_spec(module) is None
    except (ImportError, ValueError):  # a blocked finder, or a half-imported module
        return True


def message(extra: str, what: str) -> str:
    return f"{what} needs the [{extra}] extra: pip install 'cerl-deploy[{extra}]'"


def require(extra: str, what: str) -> None:
    """Raise :class:`MissingExtra` (one line naming ``extra``) unless all of its modules are installed."""
    if missing_modules(extra):
        raise MissingExtra(message(extra, what))


def exit_unless_installed(extra: str, command: str) -> None:
    """For a command-line module whose imports need ``extra``: print the one line and exit 2 (no
    traceback), even for ``--help``. Called before those imports."""
    if missing_modules(extra):
        print(f"Error: {message(extra, command)}", file=sys.stderr)
        raise SystemExit(2)
