"""Shared helpers for the exporter tests: a small checkpoint whose decisions are not all ties."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
FROZENLAKE_TREE = ROOT / "examples" / "trees" / "frozenlake.json"
TASK = "frozenlake-4x4"
IMAGE_SIZE = 32


def make_checkpoint(image_size: int = IMAGE_SIZE, seed: int = 0, image_encoder: str = "table3"):
    """An untrained classifier with a rescaled head: p(true) spread over (0, 1), not stuck at 0.5."""
    import torch
    from torch import nn

    from cerl_deploy.tree import TreeSpec
    from training.checkpoint import Checkpoint
    from training.model import ClassifierConfig, ConditionClassifier

    torch.manual_seed(seed)
    spec = TreeSpec.load(FROZENLAKE_TREE)
    model = ConditionClassifier(ClassifierConfig(vocab_size=len(spec.vocabulary), image_size=image_size,
                                                 image_encoder=image_encoder)).eval()
    # Replace the (near-zero) last layer by a random direction of the hidden features, scaled so
    # that the logit difference has std 3 on real frames and centred so decisions split ~50/50.
    images = torch.from_numpy(real_images(64, image_size, seed_base=920_000 + seed))
    with torch.no_grad():
        features = model.encode_images(images)
        hidden = model.actor[:-1](torch.cat(
            [features[:, None, :].expand(-1, len(spec.vocabulary), -1),
             model.encode_queries()[None].expand(len(images), -1, -1)], dim=-1))
        direction = torch.randn(hidden.shape[-1])
        diff = hidden @ direction
        scale = 3.0 / diff.std()
        centre = (diff * scale).median() + 0.25  # off the median: no pair sits right at p = 0.5
        last: nn.Linear = model.actor[-1]
        last.weight.copy_(torch.stack([-direction * scale / 2, direction * scale / 2]))
        last.bias.copy_(torch.stack([centre / 2, -centre / 2]))
    return Checkpoint(model=model, vocabulary=spec.vocabulary, tree=spec, task=TASK, method="untrained")


@pytest.fixture(scope="module")
def checkpoint_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "model.pt"
    make_checkpoint().save(path)
    return path


_SHARED: dict[str, object] = {}


def shared_export(tmp_path_factory):
    """(checkpoint, fp32 ONNX path), exported once per test session (dynamo export takes seconds)."""
    if "export" not in _SHARED:
        from exporters.onnx_export import export_onnx

        ck = make_checkpoint()
        path = tmp_path_factory.mktemp("shared_export") / "model.onnx"
        export_onnx(ck, path, export_time="2025-01-02T03:04:05Z")
        _SHARED["export"] = (ck, path)
    return _SHARED["export"]


def real_images(count: int, image_size: int = IMAGE_SIZE, seed_base: int = 910_000) -> np.ndarray:
    from cerl_deploy.tree import TreeSpec
    from exporters.observations import rollout_observations

    spec = TreeSpec.load(FROZENLAKE_TREE)
    return rollout_observations(TASK, image_size, spec.vocabulary, count, seed_base=seed_base, tree=spec).images


def zip_with(path: Path, members: dict[str, bytes], symlinks: dict[str, str] | None = None) -> Path:
    """A zip file with exactly these members (names taken literally), plus optional symlink entries."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, data in members.items():
            info = zipfile.ZipInfo(name)
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, data)
        for name, target in (symlinks or {}).items():
            info = zipfile.ZipInfo(name)
            info.create_system = 3
            info.external_attr = (0o120777) << 16
            zf.writestr(info, target)
    path.write_bytes(buf.getvalue())
    return path


def zip_members(path: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as zf:
        return {n: zf.read(n) for n in zf.namelist()}
