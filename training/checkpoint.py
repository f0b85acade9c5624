"""The checkpoint file ``model.pt``: plain tensors and plain containers only.

It loads with ``torch.load(path, weights_only=True)`` (no pickled objects, so an untrusted file
cannot run code). Contents::

    {
      "format": "cerl-checkpoint", "format_version": 1,
      "state_dict": {name: tensor},          # ConditionClassifier weights
      "config": {...},                       # ClassifierConfig fields
      "vocabulary": [query, ...],            # the model's query ids, by position
      "tree": {"json": canonical tree JSON, "sha256": hex, "source": path},
      "task": "frozenlake-4x4", "method": "cerl",
      "metrics": {name: number},             # final report (success_rate, decision_accuracy, ...)
      "extra": {...},                        # optional plain data: training state for --resume
      "env": {...} | None,                   # an own env's options (EnvSpec.to_dict); None for a built-in task
    }

``env`` is what ``cerl-export`` puts into a bundle's ``env.json`` so that ``cerl-run --bundle`` plays
the same env without its options repeated; it is data (strings and numbers), read back by
:meth:`cerl_deploy.tasks.env_spec.EnvSpec.from_dict`.
"""

from __future__ import annotations

import os
import pickle
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from cerl_deploy.cli import new_file_mode
from cerl_deploy.errors import CerlError
from cerl_deploy.tree import TreeSpec
from training.model import ClassifierConfig, ConditionClassifier

FORMAT = "cerl-checkpoint"
FORMAT_VERSION = 1


class CheckpointError(CerlError):
    """A file that is not a usable cerl checkpoint."""


@dataclass
class Checkpoint:
    model: ConditionClassifier
    vocabulary: tuple[str, ...]
    tree: TreeSpec
    task: str
    method: str
    metrics: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    env: dict[str, Any] | None = None
    """An own env's options; ``None``: the options this process registered for ``task``, if it is
    an own env (what training used), else none."""

    def env_record(self) -> dict[str, Any] | None:
        """The own-env options saved with the checkpoint (``None`` for a built-in task or frames)."""
        if self.env is not None:
            return dict(self.env)
        from cerl_deploy.tasks.env_spec import env_config

        return env_config(self.task).get("env")

    def to_payload(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "state_dict": {k: v.detach().cpu().contiguous() for k, v in self.model.state_dict().items()},
            "config": self.model.config.to_dict(),
            "vocabulary": list(self.vocabulary),
            "tree": {"json": self.tree.canonical_json(), "sha256": self.tree.sha256, "source": self.tree.source},
            "task": self.task,
            "method": self.method,
            "metrics": dict(self.metrics),
            "extra": self.extra,
            "env": self.env_record(),
        }

    def save(self, path: str | Path) -> None:
        """Write atomically (a killed run never leaves a truncated checkpoint behind)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        os.close(fd)
        try:
            torch.save(self.to_payload(), tmp)
            os.chmod(tmp, new_file_mode())  # mkstemp made it 0600
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    @classmethod
    def load(cls, path: str | Path) -> "Checkpoint":
        source = str(path)
        try:
            with open(source, "rb") as fh:
                is_zip = fh.read(4) == b"PK\x03\x04"  # torch.save writes a zip archive
        except FileNotFoundError:
            raise CheckpointError(f"{source}: no such file") from None
        except OSError as exc:
            raise CheckpointError(f"{source}: cannot read: {exc.strerror}") from None
        if not is_zip:
            raise CheckpointError(f"{source}: not a torch checkpoint file")
        try:
            payload = torch.load(source, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as exc:
            if "Weights only load failed" in str(exc):
                raise CheckpointError(f"{source}: holds pickled Python objects, not plain weights; "
                                      "refusing to unpickle it (weights_only=True)") from None
            raise CheckpointError(f"{source}: not a torch checkpoint file") from None
        except Exception as exc:  # zip errors, EOFError, RuntimeError from torch's reader
            raise CheckpointError(f"{source}: not a torch checkpoint file ({type(exc).__name__})") from None
        return cls.from_payload(payload, source)

    @classmethod
    def from_payload(cls, payload: Any, source: str = "<checkpoint>") -> "Checkpoint":
        if not isinstance(payload, dict) or payload.get("format") != FORMAT:
            raise CheckpointError(f"{source}: not a cerl checkpoint (no 'format': '{FORMAT}' entry)")
        if payload.get("format_version") != FORMAT_VERSION:
            raise CheckpointError(f"{source}: checkpoint format version {payload.get('format_version')!r}, "
                                  f"this version reads {FORMAT_VERSION}")
        try:
            config = ClassifierConfig(**payload["config"])
            model = ConditionClassifier(config)
            model.load_state_dict(payload["state_dict"])
            tree = TreeSpec.from_json(payload["tree"]["json"], source=payload["tree"].get("source") or source)
            vocabulary = tuple(payload["vocabulary"])
        except CerlError:
            raise
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise CheckpointError(f"{source}: damaged cerl checkpoint: {exc}".splitlines()[0]) from None
        if len(vocabulary) != config.vocab_size:
            raise CheckpointError(f"{source}: vocabulary has {len(vocabulary)} queries, model expects {config.vocab_size}")
        fields = {}
        for name, kind in (("task", str), ("method", str), ("metrics", dict), ("extra", dict)):
            value = payload.get(name, kind())
            if not isinstance(value, kind):
                raise CheckpointError(f"{source}: damaged cerl checkpoint: {name!r} must be "
                                      f"{'a string' if kind is str else 'a dict'}, got {type(value).__name__}")
            fields[name] = kind(value)
        env = payload.get("env")
        if env is not None and not isinstance(env, dict):
            raise CheckpointError(f"{source}: damaged cerl checkpoint: 'env' must be a dict, got {type(env).__name__}")
        model.eval()
        return cls(model=model, vocabulary=vocabulary, tree=tree, env=env, **fields)
