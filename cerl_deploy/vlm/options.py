"""The expert options shared by ``cerl-train`` and ``cerl-run`` (click decorators and their parsing)."""

from __future__ import annotations

from typing import Any, Callable

import click

from cerl_deploy.errors import CerlError
from cerl_deploy.noise import LabelNoise
from cerl_deploy.vlm.client import VLMConfig

EXPERTS = ("oracle", "vlm")

_VLM_OPTIONS = (
    click.option("--vlm-base-url", default=None, metavar="URL",
                 help="OpenAI-compatible API base, e.g. https://api.openai.com/v1 or http://127.0.0.1:8000/v1."),
    click.option("--vlm-model", default=None, metavar="NAME", help="Model name sent with every request."),
    click.option("--vlm-api-key-env", default="OPENAI_API_KEY", show_default=True, metavar="VAR",
                 help="Environment variable holding the API key (never printed, logged or stored)."),
    click.option("--vlm-timeout", type=click.FloatRange(min=0, min_open=True), default=60.0, show_default=True,
                 help="Seconds one HTTP request may take in all, from connecting to the last byte of the response."),
    click.option("--vlm-max-attempts", type=click.IntRange(min=1), default=6, show_default=True,
                 help="HTTP attempts per answer (timeouts, 429, 5xx, dropped connections are retried)."),
    click.option("--vlm-parse-attempts", type=click.IntRange(min=1), default=3, show_default=True,
                 help="Answers asked for per question before an unreadable one is recorded as a failure."),
    click.option("--vlm-concurrency", type=click.IntRange(min=1), default=4, show_default=True,
                 help="Requests in flight at most."),
    click.option("--vlm-backoff", type=click.FloatRange(min=0), default=1.0, show_default=True,
                 help="Base of the exponential backoff between retries (seconds)."),
    click.option("--vlm-max-tokens", type=click.IntRange(min=1), default=512, show_default=True),
    click.option("--vlm-temperature", type=click.FloatRange(min=0), default=0.0, show_default=True),
    click.option("--vlm-price-input", type=click.FloatRange(min=0), default=0.0, show_default=True,
                 help="US$ per million prompt tokens (for the cost report)."),
    click.option("--vlm-price-output", type=click.FloatRange(min=0), default=0.0, show_default=True,
                 help="US$ per million completion tokens."),
    click.option("--vlm-prompt", "vlm_prompt_file", type=click.Path(dir_okay=False), default=None,
                 help="Prompt template replacing the task's ({condition}, {context}, {previous_thought})."),
)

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
    """Adds the ``--vlm-*`` options; the command receives them as keyword arguments."""
    return _apply(_VLM_OPTIONS, fn)


def noise_options(fn: Callable) -> Callable:
    return _apply(_NOISE_OPTIONS, fn)


VLM_KEYS = ("vlm_base_url", "vlm_model", "vlm_api_key_env", "vlm_timeout", "vlm_max_attempts", "vlm_parse_attempts",
            "vlm_concurrency", "vlm_backoff", "vlm_max_tokens", "vlm_temperature", "vlm_price_input",
            "vlm_price_output", "vlm_prompt_file")


def pop_vlm_config(expert: str, options: dict[str, Any]) -> VLMConfig | None:
    """Remove the ``vlm_*`` keys from ``options``; a :class:`VLMConfig` when ``expert == "vlm"``."""
    values = {k: options.pop(k) for k in VLM_KEYS}
    if expert != "vlm":
        given = [k for k in ("vlm_base_url", "vlm_model", "vlm_prompt_file") if values[k] is not None]
        if given:
            raise click.UsageError(f"--{given[0].replace('_', '-')} needs --expert vlm")
        return None
    missing = [k for k in ("vlm_base_url", "vlm_model") if not values[k]]
    if missing:
        raise click.UsageError(f"--expert vlm needs --{missing[0].replace('_', '-')}")
    try:
        return VLMConfig(
            base_url=values["vlm_base_url"], model=values["vlm_model"], api_key_env=values["vlm_api_key_env"],
            timeout_s=values["vlm_timeout"], max_attempts=values["vlm_max_attempts"],
            parse_attempts=values["vlm_parse_attempts"], concurrency=values["vlm_concurrency"],
            backoff_s=values["vlm_backoff"], backoff_max_s=max(30.0, values["vlm_backoff"]),
            max_tokens=values["vlm_max_tokens"], temperature=values["vlm_temperature"],
            price_input=values["vlm_price_input"], price_output=values["vlm_price_output"],
            prompt_file=values["vlm_prompt_file"],
        )
    except CerlError as exc:
        raise click.UsageError(str(exc)) from None


def noise_from_options(expert: str, rate: float, per_query: tuple[str, ...]) -> LabelNoise:
    if expert != "oracle" and (rate or per_query):
        raise click.UsageError("--expert-noise and --expert-noise-query apply to --expert oracle")
    try:
        return LabelNoise.from_options(rate, per_query)
    except CerlError as exc:
        raise click.UsageError(str(exc)) from None


__all__ = ["EXPERTS", "noise_from_options", "noise_options", "pop_vlm_config", "vlm_options"]
