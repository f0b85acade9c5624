"""A user's ground truth for their own env: ``--oracle module:function``.

Two forms are accepted, both importable from the working folder or ``PYTHONPATH``:

- a function ``truth(env, obs, info, query) -> bool``: answers every query (``env`` is the user's
  own env, unwrapped; ``obs`` its last observation as the env returned it; ``info`` its last info);
- an object (or a class, instantiated without arguments) with one method per query, named after
  the query's text in lower case with every run of other characters turned into ``_``
  (``"Is the goal left?"`` -> ``is_the_goal_left``), each ``method(env, obs, info) -> bool``;
  a ``dict`` mapping query texts to such functions works the same way.

An oracle that raises, or returns anything but a bool (``numpy.bool_`` counts), is an
:class:`OracleFailed`: one line naming the oracle and the query. It is an
:class:`~cerl_deploy.errors.ExpertUnavailable`, so ``cerl-train`` keeps every label bought before
it and says how to resume.
"""

from __future__ import annotations

import importlib
import inspect
import re
import sys
from typing import Any, Callable

import numpy as np

from cerl_deploy.errors import CerlError, ExpertUnavailable, UnknownQueryError


class OracleFailed(ExpertUnavailable):
    """A user's oracle raised or answered something other than a bool."""


def import_object(reference: str, what: str) -> Any:
    """``module:attr`` (``attr`` may be dotted) imported with the working folder on ``sys.path``."""
    module_name, sep, attr = reference.partition(":")
    if not sep or not module_name or not attr:
        raise CerlError(f"{what} {reference!r}: expected module:name (e.g. mymod:MyEnv)")
    if "" not in sys.path and "." not in sys.path:
        sys.path.insert(0, "")  # the working folder, as `python -m` would have it
    try:
        obj: Any = importlib.import_module(module_name)
    except Exception as exc:  # a user's module may fail in any way; report it in one line
        raise CerlError(f"{what} {reference!r}: cannot import {module_name!r} ({type(exc).__name__}: {exc})") from None
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise CerlError(f"{what} {reference!r}: module {module_name!r} has no {attr!r}") from None
    return obj


def method_name(query: str) -> str:
    """The method an oracle object answers ``query`` with (see the module docstring)."""
    return re.sub(r"[^0-9a-z]+", "_", query.lower()).strip("_")


class AnyQuery:
    """The set of queries a function oracle answers: all of them."""

    def __contains__(self, query: object) -> bool:
        return isinstance(query, str)

    def __repr__(self) -> str:
        return "AnyQuery()"


class UserOracle:
    """A loaded ``--oracle``: ``oracle(env, obs, info, query) -> bool``, checked."""

    def __init__(self, target: Any, reference: str):
        self.reference = reference
        if isinstance(target, type):
            try:
                target = target()
            except Exception as exc:
                raise CerlError(f"oracle {reference!r}: cannot instantiate it without arguments ({exc})") from None
        self._target = target
        if isinstance(target, dict):
            self.queries: Any = frozenset(target)
        elif _is_plain_function(target):
            self.queries = AnyQuery()
        else:
            self.queries = _MethodQueries(target)

    def _predicate(self, query: str) -> Callable[..., Any]:
        target = self._target
        if isinstance(target, dict):
            fn = target.get(query)
        elif isinstance(self.queries, AnyQuery):
            return lambda env, obs, info: target(env, obs, info, query)
        else:
            fn = getattr(target, method_name(query), None)
        if fn is None:
            raise UnknownQueryError(f"oracle {self.reference!r} cannot answer the query {query!r}"
                                    + ("" if isinstance(target, dict) else f" (no method {method_name(query)}())"))
        return fn

    def __call__(self, env: Any, obs: Any, info: dict, query: str) -> bool:
        predicate = self._predicate(query)
        try:
            answer = predicate(env, obs, info)
        except Exception as exc:
            raise OracleFailed(f"oracle {self.reference!r} raised {type(exc).__name__} for the query {query!r}: {exc}") from None
        if not isinstance(answer, (bool, np.bool_)):
            raise OracleFailed(f"oracle {self.reference!r} returned {answer!r} ({type(answer).__name__}) for the query "
                               f"{query!r}; it must return a bool")
        return bool(answer)


def _is_plain_function(target: Any) -> bool:
    """A function (or a callable object without public methods) is the ``(env, obs, info, query)`` form."""
    if inspect.isfunction(target) or inspect.isbuiltin(target) or inspect.ismethod(target):
        return True
    return callable(target) and not _public_methods(target)


def _public_methods(target: Any) -> list[str]:
    return [n for n in dir(target) if not n.startswith("_") and callable(getattr(target, n, None))]


class _MethodQueries:
    """Membership for an oracle object: the queries it has a method for."""

    def __init__(self, target: Any):
        self._target = target

    def __contains__(self, query: object) -> bool:
        return isinstance(query, str) and callable(getattr(self._target, method_name(query), None))


def load_oracle(reference: str) -> UserOracle:
    """Import ``module:function`` (or an object / class / dict, see the module docstring)."""
    target = import_object(reference, "--oracle")
    if not callable(target) and not isinstance(target, dict) and not _public_methods(target):
        raise CerlError(f"--oracle {reference!r}: not a function, an object with query methods, or a dict")
    return UserOracle(target, reference)
