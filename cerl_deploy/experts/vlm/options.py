"""The expert options shared by ``cerl-train`` and ``cerl-run`` (click decorators and their parsing)."""

from __future__ import annotations

from dataclasses import MISSING, dataclass, fields
from typing import Any, Callable

import click

from cerl_deploy.errors import CerlError
from cerl_deploy.experts.noise import LabelNoise
from cerl_deploy.experts.vlm.config import VLMConfig



@dataclass(frozen=True)
class _VLMOption:
    """A ``--vlm-*`` option generated from a :class:`VLMConfig` field (its default is the field's)."""

    flag: str
    field: str
    type: Any = None
    metavar: str | None = None
    help: str | None = None


_VLM_OPTIONS = (
    _VLMOption("--vlm-base-url", "base_url", metavar="URL",
               help="OpenAI-compatible API base, e.g. https://api.openai.com/v1 or http://127.0.0.1:8000/v1."),
    _VLMOption("--vlm-model", "model", metavar="NAME", help="Model name sent with every request."),
    _VLMOption("--vlm-api-key-env", "api_key_env", metavar="VAR",
               help="Environment variable holding the API key (never printed, logged or stored)."),
    _VLMOption("--vlm-timeout", "timeout_s", click.FloatRange(min=0, min_open=True),
               help="Seconds to wait for the connection and for each read of a response."),
    _VLMOption("--vlm-max-attempts", "max_attempts", click.IntRange(min=1),
               help="HTTP attempts per answer (timeouts, 429, 5xx, dropped connections are retried)."),
    _VLMOption("--vlm-parse-attempts", "parse_attempts", click.IntRange(min=1),
               help="Answers asked for per question before an unreadable one is recorded as a failure."),
    _VLMOption("--vlm-concurrency", "concurrency", click.IntRange(min=1), help="Requests in flight at most."),
    _VLMOption("--vlm-backoff", "backoff_s", click.FloatRange(min=0),
               help="Base of the exponential backoff between retries (seconds)."),
    _VLMOption("--vlm-max-tokens", "max_tokens", click.IntRange(min=1)),
    _VLMOption("--vlm-temperature", "temperature", click.FloatRange(min=0)),
    _VLMOption("--vlm-price-input", "price_input", click.FloatRange(min=0),
               help="US$ per million prompt tokens (for the cost report)."),
    _VLMOption("--vlm-price-output", "price_output", click.FloatRange(min=0), help="US$ per million completion tokens."),
    _VLMOption("--vlm-prompt", "prompt_file", click.Path(dir_okay=False),
               help="Prompt template replacing the task's ({condition}, {context}, {previous_thought})."),
)
"""The VLM settings a command line can give; the rest of :class:`VLMConfig` keeps its defaults."""

_REQUIRED = ("base_url", "model")  # fields without a default: --expert vlm needs them


def _key(option: _VLMOption) -> str:
    """The keyword argument a command receives for ``option``: ``vlm_`` + the field's name."""
    return f"vlm_{option.field}"


def _click_option(option: _VLMOption) -> Callable:
    default = _FIELDS[option.field].default
    default = None if default is MISSING else default
    return click.option(option.flag, _key(option), type=option.type, default=default, metavar=option.metavar,
                        show_default=default is not None, help=option.help)


_FIELDS = {f.name: f for f in fields(VLMConfig)}

_NOISE_OPTIONS = (
    click.option("--expert-noise", type=click.FloatRange(0, 1), default=0.0, show_default=True,
                 help="Oracle only: flip probability of its answers (emulates an imperfect VLM)."),
    click.option("--expert-noise-query", multiple=True, metavar="QUERY=RATE",
                 help="Oracle only: a flip probability for one query (repeatable; split at the last '=')."),
)


def _apply(options, fn: Callable) -> Callable:
    for option in reversed(options):
        fn = option(fn)
    return fn


def vlm_options(fn: Callable) -> Callable:
    """Adds the ``--vlm-*`` options; the command receives them as keyword arguments ``vlm_<field>``."""
    return _apply([_click_option(o) for o in _VLM_OPTIONS], fn)


def noise_options(fn: Callable) -> Callable:
    return _apply(_NOISE_OPTIONS, fn)


VLM_KEYS = tuple(_key(o) for o in _VLM_OPTIONS)


def pop_vlm_config(expert: str, options: dict[str, Any]) -> VLMConfig | None:
    """Remove the ``vlm_*`` keys from ``options``; a :class:`VLMConfig` when ``expert == "vlm"``."""
    values = {o.field: options.pop(_key(o)) for o in _VLM_OPTIONS}
    flags = {o.field: o.flag for o in _VLM_OPTIONS}
    if expert != "vlm":
        given = [f for f in (*_REQUIRED, "prompt_file") if values[f] is not None]
        if given:
            raise click.UsageError(f"{flags[given[0]]} needs --expert vlm")
        return None
    missing = [f for f in _REQUIRED if not values[f]]
    if missing:
        raise click.UsageError(f"--expert vlm needs {flags[missing[0]]}")
    try:
        # the backoff cap follows a base set above it
        return VLMConfig(**values, backoff_max_s=max(_FIELDS["backoff_max_s"].default, values["backoff_s"]))
    except CerlError as exc:
        raise click.UsageError(str(exc)) from None


def noise_from_options(expert: str, rate: float, per_query: tuple[str, ...]) -> LabelNoise:
    if expert != "oracle" and (rate or per_query):
        raise click.UsageError("--expert-noise and --expert-noise-query apply to --expert oracle")
    try:
        return LabelNoise.from_options(rate, per_query)
    except CerlError as exc:
        raise click.UsageError(str(exc)) from None


__all__ = ["noise_from_options", "noise_options", "pop_vlm_config", "vlm_options"]
