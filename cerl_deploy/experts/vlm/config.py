"""The VLM expert's settings: plain data, importable without the ``[vlm]`` extra (httpx)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from cerl_deploy.errors import CerlError


@dataclass(frozen=True)
class VLMConfig:
    """Where the VLM is and how to talk to it. Holds the *name* of the key's variable, never a key."""

    base_url: str
    """e.g. ``https://api.openai.com/v1`` or ``http://127.0.0.1:8000/v1``."""
    model: str
    api_key_env: str = "OPENAI_API_KEY"
    """Environment variable holding the API key (unset or empty: no Authorization header)."""
    timeout_s: float = 60.0
    """Seconds one HTTP request may take in all: connecting, sending, and reading the whole response."""
    max_response_bytes: int = 8 << 20
    """Bytes of one response body at most (decoded); a longer one is refused unread past this."""
    max_attempts: int = 6
    """HTTP attempts per answer (1 + retries)."""
    parse_attempts: int = 3
    """Answers asked for per question before it is recorded as a failure."""
    concurrency: int = 4
    """HTTP requests in flight at most."""
    backoff_s: float = 1.0
    backoff_max_s: float = 30.0
    retry_after_max_s: float = 120.0
    temperature: float = 0.0
    max_tokens: int = 512
    price_input: float = 0.0
    """US$ per million prompt tokens."""
    price_output: float = 0.0
    """US$ per million completion tokens."""
    prompt_file: str | None = None
    """A prompt template replacing the task's (see :mod:`cerl_deploy.experts.vlm.prompts`)."""

    def __post_init__(self) -> None:
        url = str(self.base_url).strip().rstrip("/")
        if not url.startswith(("http://", "https://")):
            raise CerlError(f"--vlm-base-url must be an http:// or https:// URL, got {self.base_url!r}")
        object.__setattr__(self, "base_url", url)
        if not str(self.model).strip():
            raise CerlError("--vlm-model must name the model")
        for name in ("max_attempts", "parse_attempts", "concurrency", "max_tokens", "max_response_bytes"):
            if int(getattr(self, name)) < 1:
                raise CerlError(f"VLM setting {name} must be at least 1, got {getattr(self, name)}")
        for name in ("timeout_s", "backoff_s", "backoff_max_s", "retry_after_max_s", "price_input", "price_output",
                     "temperature"):
            if float(getattr(self, name)) < 0:
                raise CerlError(f"VLM setting {name} must not be negative, got {getattr(self, name)}")
        if float(self.timeout_s) == 0:
            raise CerlError("--vlm-timeout must be positive")

    @property
    def endpoint(self) -> str:
        return f"{self.base_url}/chat/completions"

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "VLMConfig":
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})

    def cost(self, prompt_tokens: int, completion_tokens: int) -> float:
        return (prompt_tokens * self.price_input + completion_tokens * self.price_output) / 1e6
