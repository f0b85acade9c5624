"""The options of an own env (``--env`` and friends) and where a run's options are held.

Torch- and gymnasium-free: ``cerl-check`` and ``cerl-run`` parse these before anything heavy is
imported; :mod:`cerl_deploy.tasks.custom_env` (gymnasium) makes the env from an :class:`EnvSpec`.
The options of a run are held in a process-wide registry under the ``--env`` string
(:func:`register`), so the name alone flows through training as its ``task`` and
:func:`cerl_deploy.tasks.make_env` makes the same env anywhere in the process. See
:mod:`cerl_deploy.tasks.custom_env` for what each option means.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import click

from cerl_deploy.errors import CerlError

DEFAULT_MAX_STEPS = 100
IMAGE_SOURCES = ("obs", "render")


@dataclass(frozen=True)
class EnvSpec:
    """How to make and read one own env (the ``--env`` options)."""

    env: str
    """A registered gymnasium id or an entry point ``module:attr``."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """Keyword arguments for ``gymnasium.make`` or the entry point."""
    obs_key: str | None = None
    """The ``Dict`` observation entry that holds the image."""
    image_from: str = "obs"
    """``obs`` (the observation) or ``render`` (``env.render()``)."""
    action_map: dict[str, int] | None = None
    """Tree action label -> env action; ``None``: the env's own ``action_names``."""
    success_key: str = "success"
    """The info key that says the episode succeeded."""
    oracle: str | None = None
    """``module:function`` of the user's ground truth."""
    max_steps: int | None = None
    """Truncate episodes after this many steps (``None``: the env's limit, else 100)."""

    def __post_init__(self) -> None:
        if self.image_from not in IMAGE_SOURCES:
            raise CerlError(f"--image-from must be one of {', '.join(IMAGE_SOURCES)}, got {self.image_from!r}")
        if self.max_steps is not None and self.max_steps < 1:
            raise CerlError(f"--max-steps must be at least 1, got {self.max_steps}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Any, where: str) -> "EnvSpec":
        """An env record (a checkpoint's ``env``, a bundle's ``env.json``) back as a spec; plain data
        only, checked field by field (one :class:`CerlError` line naming the field)."""
        if not isinstance(data, dict):
            raise CerlError(f"{where}: $: expected an object of env options, got {type(data).__name__}")
        unknown = sorted(set(data) - set(_FIELD_TYPES))
        if unknown:
            raise CerlError(f"{where}: $.{unknown[0]}: unknown env option (expected {', '.join(_FIELD_TYPES)})")
        for key, kinds in _FIELD_TYPES.items():
            value = data.get(key)
            if (key == "env" and not isinstance(value, str)) or (value is not None and (
                    isinstance(value, bool) or not isinstance(value, kinds))):
                raise CerlError(f"{where}: $.{key}: expected {_FIELD_NAMES[key]}, got {value!r:.60}")
        action_map = data.get("action_map")
        if action_map is not None and not all(type(v) is int for v in action_map.values()):
            raise CerlError(f"{where}: $.action_map: expected label: integer action pairs")
        values = {k: v for k, v in data.items() if v is not None}
        return cls(**values)


_FIELD_TYPES: dict[str, Any] = {"env": str, "env_kwargs": dict, "obs_key": str, "image_from": str,
                                 "action_map": dict, "success_key": str, "oracle": str, "max_steps": int}
_FIELD_NAMES = {"env": "a string", "env_kwargs": "an object", "obs_key": "a string or null", "image_from": "a string",
                "action_map": "an object or null", "success_key": "a string", "oracle": "a string or null",
                "max_steps": "an integer or null"}
_REGISTRY: dict[str, EnvSpec] = {}


def register(spec: EnvSpec) -> str:
    """Hold ``spec`` under its ``env`` string (replacing an earlier one) and return that name."""
    _REGISTRY[spec.env] = spec
    return spec.env


def spec_of(name: str) -> EnvSpec:
    """The registered spec of ``name``, or the default options for it."""
    return _REGISTRY.get(name) or EnvSpec(env=name)


def describe(name: str) -> dict[str, Any] | None:
    """The options of an own env (for ``config.json``); ``None`` for a built-in task."""
    from cerl_deploy.tasks import is_builtin

    return None if is_builtin(name) else spec_of(name).to_dict()


OPTION_KEYS = ("env_kwargs", "obs_key", "image_from", "action_map", "success_key", "oracle", "max_steps")


def env_options(fn: Callable) -> Callable:
    """The own-env options (``--env-kwargs`` ... ``--max-steps``) of cerl-train, cerl-run, cerl-check."""
    for option in reversed([
        click.option("--env-kwargs", default=None, metavar="JSON", help="Keyword arguments for an own env (a JSON object)."),
        click.option("--obs-key", default=None, help="The Dict observation entry that holds the image."),
        click.option("--image-from", type=click.Choice(IMAGE_SOURCES), default=None,
                     help="Image from the observation (default) or from render()."),
        click.option("--action-map", default=None, metavar="MAP",
                     help="Tree action labels -> env actions: left=0,right=1 or a JSON file (default: the env's action_names)."),
        click.option("--success-key", default=None, help="Info key of success (default: success, else a positive final reward)."),
        click.option("--oracle", default=None, metavar="MODULE:FUNCTION",
                     help="Ground truth (env, obs, info, query) -> bool for an own env."),
        click.option("--max-steps", type=click.IntRange(min=1), default=None,
                     help="Truncate an own env's episodes (default: its limit, else 100)."),
    ]):
        fn = option(fn)
    return fn


def pop_options(options: dict[str, Any]) -> dict[str, Any]:
    """Remove the own-env option values from a click ``options`` dict and return them."""
    return {k: options.pop(k, None) for k in OPTION_KEYS}


def resolve_env(name: str | None, values: dict[str, Any], recorded: EnvSpec | None = None) -> str | None:
    """The task name for ``--env NAME`` and the own-env options: a built-in task's CLI name, or
    ``NAME`` registered with its options. Own-env options with a built-in task are an error.

    ``recorded``: the options a checkpoint or bundle recorded for ``NAME`` (:func:`recorded_spec`);
    the options given here override them one by one, the rest are taken from it."""
    given = [k for k in OPTION_KEYS if values.get(k) is not None]
    if name is None:
        if given:
            raise CerlError(f"--{given[0].replace('_', '-')} needs --env")
        return None
    from cerl_deploy.tasks import get_task, is_builtin

    if is_builtin(name):
        if given:
            raise CerlError(f"--{given[0].replace('_', '-')} is for own envs; {name!r} is a built-in task")
        return get_task(name).name
    base = recorded if recorded is not None and recorded.env == name else EnvSpec(env=name)
    parsed = {"env_kwargs": _parse_kwargs(values.get("env_kwargs")), "action_map": parse_action_map(values.get("action_map"))}
    given = {k: parsed.get(k, values.get(k)) for k in OPTION_KEYS if values.get(k) not in (None, "")}
    return register(replace(base, **given))


def recorded_spec(record: Any, where: str, *, explicit: str | None = None) -> EnvSpec | None:
    """The env options a checkpoint or bundle recorded (plain data, ``None`` if none), to be used
    for its task when no other ``--env`` (``explicit``) is named.

    Using them makes an env: an entry point's module is imported and called. So a recorded entry
    point (of the env or the oracle) is used only when its module lives in the working folder or
    on ``PYTHONPATH``, the places an own env is run from, never one of the standard library or of
    installed packages (a bundle from elsewhere cannot make ``cerl-run`` call ``os:system``); a
    registered gymnasium id is used as it is. Otherwise the line says to pass ``--env``.
    """
    if record is None:
        return None
    spec = EnvSpec.from_dict(record, where)
    if explicit is not None and explicit != spec.env:
        return None
    for what, reference in (("env", spec.env), ("oracle", spec.oracle)):
        if reference and ":" in reference:
            _check_local_module(reference, f"{where}: $.{what}")
    return spec


def _check_local_module(reference: str, where: str) -> None:
    """A recorded ``module:attr`` whose module is found under the working folder or a PYTHONPATH
    entry (found, not imported: ``find_spec`` of a top-level module runs none of its code)."""
    import importlib.util
    import os
    import sys

    top = reference.partition(":")[0].split(".")[0]
    if "" not in sys.path and "." not in sys.path:
        sys.path.insert(0, "")  # the working folder, as import_object has it
    try:
        found = importlib.util.find_spec(top) if top.isidentifier() else None
    except (ImportError, ValueError):
        found = None
    if found is None:
        raise CerlError(f"{where}: {reference!r}: module {top!r} is not importable here; run from the folder "
                        f"that holds it (or put it on PYTHONPATH), or pass --env and its options")
    origin = found.origin if found.origin not in (None, "built-in", "frozen") else None
    locations = [origin] if origin else list(found.submodule_search_locations or [])
    roots = [Path.cwd(), *(Path(p) for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p)]
    resolved = [Path(p).resolve() for p in locations]
    if not resolved or not all(any(r.is_relative_to(root.resolve()) for root in roots) for r in resolved):
        raise CerlError(f"{where}: {reference!r}: module {top!r} is not in the working folder or on PYTHONPATH "
                        f"(found at {locations[0] if locations else 'a built-in module'}); a recorded entry point "
                        f"is only used from there: pass --env {reference} (and its options) to use it anyway")


def _parse_kwargs(text: str | None) -> dict[str, Any]:
    if not text:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CerlError(f"--env-kwargs: not JSON ({exc.msg} at column {exc.colno})") from None
    if not isinstance(value, dict):
        raise CerlError(f"--env-kwargs: expected a JSON object, got {type(value).__name__}")
    return value


def parse_action_map(text: str | None) -> dict[str, int] | None:
    """``left=0,right=1`` or the path of a JSON object ``{"left": 0, ...}``."""
    if not text:
        return None
    if "=" not in text:
        path = Path(text)
        try:
            value = json.loads(path.read_text(encoding="utf-8"))
        except OSError as exc:
            raise CerlError(f"--action-map {text}: not label=index pairs and not a readable file ({exc.strerror})") from None
        except json.JSONDecodeError as exc:
            raise CerlError(f"{path}: not JSON ({exc.msg} at line {exc.lineno})") from None
        if not isinstance(value, dict):
            raise CerlError(f"{path}: $: expected an object of label: action index")
        for label, action in value.items():
            if isinstance(action, bool) or not isinstance(action, int):
                raise CerlError(f"{path}: $.{label}: expected an integer action, got {action!r}")
        return {str(k): v for k, v in value.items()}
    mapping: dict[str, int] = {}
    for item in text.split(","):
        label, sep, action = item.partition("=")
        label, action = label.strip(), action.strip()
        try:
            mapping[label] = int(action)
        except ValueError:
            raise CerlError(f"--action-map: {item!r} is not label=integer") from None
        if not sep or not label:
            raise CerlError(f"--action-map: {item!r} is not label=integer")
    return mapping


def check_env_fits(spec, name: str, seed: int = 0) -> list[str]:
    """What ``cerl-check --env`` finds wrong between a tree and an own env: one line per problem
    (every action label mapped; the oracle answers every query with a bool at a reset state)."""
    from cerl_deploy.tasks import make_env  # gymnasium: only when an env is checked

    env = make_env(name, image_size=8)
    problems = []
    try:
        env.reset(seed=seed)
        for node in spec.action_nodes:
            try:
                env.action_index(node.function)
            except CerlError as exc:
                problems.append(f"{node.path}.function: {exc}")
        for query in spec.vocabulary:
            try:
                env.answer(query)
            except CerlError as exc:
                problems.append(f"query {query!r}: {exc}")
    finally:
        env.close()
    return problems


def resolve_task(env: str | None, values: dict[str, Any], tree: str | None, frames: str | None = None) -> str:
    """``cerl-train``'s task name from ``--env`` (a built-in task or an own env) or ``--frames``, and
    the own-env options."""
    chosen = [flag for flag, value in (("--env", env), ("--frames", frames)) if value is not None]
    if len(chosen) != 1:
        raise CerlError("give one of --env (a built-in task, a gymnasium id or module:Class) or --frames (recorded "
                        "frames)" + (f", not {' and '.join(chosen)}" if chosen else ""))
    if frames is not None:
        resolve_env(None, values)  # own-env options without an env are an error
        return FRAMES_TASK
    name = resolve_env(env, values)
    from cerl_deploy.tasks import is_builtin

    if tree is None and not is_builtin(name):  # type: ignore[arg-type]
        raise CerlError(f"--env {env}: an own env needs its tree (--tree T.json)")
    return name  # type: ignore[return-value]


FRAMES_TASK = ""
"""The task name of a model trained on recorded frames (no env: ``cerl-run`` needs ``--env``)."""


def env_config(name: str) -> dict[str, Any]:
    """``{"env": options}`` of an own env for a run's ``config.json``; ``{}`` for a built-in task."""
    options = describe(name) if name else None
    return {} if options is None else {"env": options}
