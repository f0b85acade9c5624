"""Errors a user can act on: each one renders as a single line naming the file and the place."""

from __future__ import annotations


class CerlError(Exception):
    """Base of every error the CLIs report as one line with exit code 2 (no traceback)."""


class TreeError(CerlError):
    """A behavior-tree file that cannot be used: bad JSON, an unknown type, a missing field."""

    def __init__(self, source: str, path: str, message: str):
        self.source = source
        self.path = path
        self.message = message
        super().__init__(f"{source}: {path}: {message}" if path else f"{source}: {message}")


class TickError(CerlError):
    """A tick that did not end at exactly one action (the paper's no-dead-end assumption broke)."""


class TreeCheckError(CerlError):
    """A valid tree that the checker proves can tick into a dead end or run two actions.

    Exit code 1, as ``cerl-check`` gives such a tree (2 stays for files that are not trees).
    """

    exit_code = 1


class UnknownQueryError(CerlError):
    """A condition query that an oracle (or a model's vocabulary) cannot answer."""


class ExpertUnavailable(CerlError):
    """An expert that could not answer: its server stayed down, refused the request, or kept
    giving answers that could not be read. Nothing is guessed in its place.

    ``answers`` optionally carries what the expert did answer before failing, one entry per request
    of the failed call (``None`` where it has no answer), so that a caller can keep what was paid
    for (the labelling session commits those before re-raising).
    """

    def __init__(self, message: str, answers: list | None = None):
        super().__init__(message)
        self.answers = answers
