"""Command-line entry points. Shared here: how errors reach the user, and how outputs are written.

Every error is one line ``Error: ...`` with exit code 2 (or the error's own code): the project's
errors through :func:`reports_errors`, click's usage errors (a bad option value, a folder where a
file is expected) through :class:`Command`, which drops click's usage block and hint. Output
paths are checked with :func:`check_output_path` before any work, and files are written
atomically with the mode the umask gives a new file (:func:`new_file_mode`, 0644 typically; a
temporary file from ``mkstemp`` would otherwise stay 0600).
"""

from __future__ import annotations

import contextlib
import functools
import os
import signal
import threading
from pathlib import Path
from typing import Any, Callable, Iterator, TypeVar

import click

from cerl_deploy.errors import CerlError
from cerl_deploy.jsonio import new_file_mode, write_json, write_text  # noqa: F401  (the CLIs' writers)

F = TypeVar("F", bound=Callable[..., Any])


class UserError(click.ClickException):
    """Shown as one line ``Error: ...`` with exit code 2, never a traceback."""

    exit_code = 2


def _one_line(text: str) -> str:
    return " ".join(text.split())


class Command(click.Command):
    """A click command whose usage errors are one line ``Error: ...``, exit code 2 (click's own
    print the usage and a "Try --help" hint around it). Use as ``@click.command(cls=Command)``."""

    def make_context(self, info_name, args, parent=None, **extra):
        try:
            return super().make_context(info_name, args, parent=parent, **extra)
        except click.UsageError as exc:
            raise UserError(_one_line(exc.format_message())) from None

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except click.UsageError as exc:
            raise UserError(_one_line(exc.format_message())) from None


class Interrupted(CerlError):
    """SIGINT or SIGTERM stopped a command (exit code 130, as a shell reports Ctrl-C)."""

    exit_code = 130


@contextlib.contextmanager
def interrupt_on_sigterm() -> Iterator[None]:
    """Within the block, SIGTERM (what batch schedulers and Ray send first) raises
    ``KeyboardInterrupt`` in the main thread, as SIGINT does, so one ``except`` handles both and
    every ``finally`` on the way out runs. Outside the main thread this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise KeyboardInterrupt(signal.Signals(signum).name)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def signal_name(exc: KeyboardInterrupt) -> str:
    """``SIGTERM`` for an interrupt raised by :func:`interrupt_on_sigterm`, else ``SIGINT``."""
    return exc.args[0] if exc.args and exc.args[0] == "SIGTERM" else "SIGINT"


def check_output_path(path: str | Path | None, option: str) -> None:
    """Fail now, in one line, when ``path`` (given with ``option``) cannot be written as a file
    later: it is a folder, or its nearest existing ancestor is a file or not writable. A missing
    parent folder is fine (writers create it)."""
    if path is None:
        return
    target = Path(path)
    if target.is_dir():
        raise CerlError(f"{option} {path}: is a folder, expected a file path")
    _check_parent(target, option, path)


def check_output_folder(path: str | Path | None, option: str) -> None:
    """:func:`check_output_path` for an output folder: ``path`` is a folder or can be made one."""
    if path is None:
        return
    target = Path(path)
    if target.exists() and not target.is_dir():
        raise CerlError(f"{option} {path}: is a file, expected a folder")
    if not target.exists():
        _check_parent(target, option, path)
    elif not os.access(target, os.W_OK | os.X_OK):
        raise CerlError(f"{option} {path}: cannot write in this folder")


def _check_parent(target: Path, option: str, shown) -> None:
    ancestor = target.absolute().parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise CerlError(f"{option} {shown}: {ancestor} is a file, not a folder")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise CerlError(f"{option} {shown}: cannot write in {ancestor}")




def reports_errors(fn: F) -> F:
    """Turn the project's errors (and unreadable files) into a one-line message with exit code 2
    (or the error's own ``exit_code``)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except CerlError as exc:
            error = UserError(str(exc))
            error.exit_code = getattr(exc, "exit_code", UserError.exit_code)
            raise error from None
        except OSError as exc:
            raise UserError(f"{exc.filename or ''}: {exc.strerror or exc}".lstrip(": ")) from None

    return wrapper  # type: ignore[return-value]


def version_option(prog_name: str) -> Callable[[F], F]:
    """``--version``: the package's version, the same for every tool."""
    from cerl_deploy import __version__

    return click.version_option(__version__, "--version", prog_name=prog_name, message="%(prog)s %(version)s")


PROBE_POLICIES = ("refuse", "warn", "off")  # cerl_deploy.probe.POLICIES, without importing onnxruntime here


def probe_option(fn: F) -> F:
    """``--probe refuse|warn|off``: what a bundle whose probe set fails on this CPU does."""
    return click.option("--probe", "probe_policy", type=click.Choice(PROBE_POLICIES), default="refuse",
                        show_default=True,
                        help="A bundle's model whose decisions on its bundled probe set fall short of the fp32 ones "
                             "on this CPU: refuse it, warn and go on, or skip the check.")(fn)


def load_bundle(path: str | Path, probe_policy: str = "refuse", **kwargs: Any):
    """``Runtime.load`` for a CLI: the probe check's verdict as one line (a warning too)."""
    import warnings

    from cerl_deploy.probe import ProbeWarning
    from cerl_deploy.runtime import Runtime

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ProbeWarning)
        runtime = Runtime.load(path, probe=probe_policy, **kwargs)
    for w in caught:
        click.echo(f"warning: {w.message}", err=True)
    if runtime.probe_report is not None:
        click.echo(runtime.probe_report.line(), err=True)
    return runtime
