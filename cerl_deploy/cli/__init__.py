"""Command-line entry points. Shared here: how errors reach the user."""

from __future__ import annotations

import functools
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable, TypeVar

import click

from cerl_deploy.errors import CerlError

F = TypeVar("F", bound=Callable[..., Any])


class UserError(click.ClickException):
    """Shown as one line ``Error: ...`` with exit code 2, never a traceback."""

    exit_code = 2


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


def write_json(path: str | Path, data: Any) -> None:
    """Write atomically: a crash never leaves a half-written file over a good one."""
    write_text(path, json.dumps(data, indent=2) + "\n")


def write_text(path: str | Path, text: str) -> None:
    """Write text atomically (a temporary file renamed over the target)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
