"""Command-line entry points. Shared here: how errors reach the user."""

from __future__ import annotations

import functools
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

