"""Recorded frames on disk: a folder of PNG/JPEG images (with an optional ``frames.jsonl`` of
per-frame context text) or an ``.npz``, loaded for ``cerl-label`` and ``cerl-train --frames``.
Decoding images needs Pillow (the ``[tasks]`` extra); the resize is :mod:`cerl_deploy.frames`'s.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cerl_deploy.errors import CerlError
from cerl_deploy.safe_json import jsonl_rows
from cerl_deploy.frames import resize_image

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
CONTEXT_FILE = "frames.jsonl"
"""Per-frame context text of a folder: one JSON object a line, {"file": ..., "text": ...}."""

@dataclass
class Frames:
    """Recorded frames: ``names[i]`` (file name or index), ``images[i]``, ``texts[i]`` (context)."""

    source: str
    names: list[str]
    images: np.ndarray  # uint8 [N, S, S, 3]
    texts: list[str]

    def index(self) -> dict[str, int]:
        return {name: i for i, name in enumerate(self.names)}


def load_frames(path: str | Path, image_size: int | None) -> Frames:
    """The frames under ``path`` resized to ``image_size`` (``None``: no resizing, all one size)."""
    path = Path(path)
    if path.is_dir():
        names, images = _read_folder(path)
        texts = _read_context(path, names)
    elif path.suffix == ".npz" and path.is_file():
        names, images, texts = _read_npz(path)
    elif not path.exists():
        raise CerlError(f"{path}: no such folder or .npz file of frames")
    else:
        raise CerlError(f"{path}: expected a folder of PNG/JPEG frames or an .npz file")
    if not images:
        raise CerlError(f"{path}: no frames (PNG or JPEG files, or an .npz 'images' array)")
    if image_size is None:
        first = images[0].shape
        for name, image in zip(names, images):
            if image.shape != first:
                raise CerlError(f"{path / name if path.is_dir() else path}: frame {name} is {image.shape[1]}x{image.shape[0]}, "
                                f"the first is {first[1]}x{first[0]}; give --image-size to resize them")
        stacked = np.stack(images)
    else:
        stacked = np.stack([resize_image(image, image_size) for image in images])
    return Frames(str(path), names, stacked, texts)


def _read_folder(folder: Path) -> tuple[list[str], list[np.ndarray]]:
    from PIL import Image, UnidentifiedImageError

    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    images = []
    for file in files:
        try:
            with Image.open(file) as image:
                images.append(np.asarray(image.convert("RGB"), dtype=np.uint8))
        except (UnidentifiedImageError, OSError, ValueError) as exc:
            raise CerlError(f"{file}: cannot decode the image ({exc})") from None
    return [f.name for f in files], images


def _read_context(folder: Path, names: list[str]) -> list[str]:
    file = folder / CONTEXT_FILE
    texts = dict.fromkeys(names, "")
    if not file.exists():
        return list(texts.values())
    for number, row in jsonl_rows(file.read_text(encoding="utf-8"), file):
        if not isinstance(row, dict) or not isinstance(row.get("file"), str):
            raise CerlError(f"{file}:{number}: $.file: expected the frame's file name")
        if row["file"] not in texts:
            raise CerlError(f"{file}:{number}: $.file: no frame {row['file']!r} in {folder}")
        text = row.get("text", "")
        if not isinstance(text, str):
            raise CerlError(f"{file}:{number}: $.text: expected a string")
        texts[row["file"]] = text
    return list(texts.values())


def _read_npz(path: Path) -> tuple[list[str], list[np.ndarray], list[str]]:
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise CerlError(f"{path}: not a readable .npz ({exc})") from None
    with data:
        if "images" not in data.files:
            raise CerlError(f"{path}: no 'images' array (it holds {', '.join(data.files) or 'nothing'})")
        images = data["images"]
        if images.dtype != np.uint8 or images.ndim != 4 or images.shape[3] != 3:
            raise CerlError(f"{path}: images: expected uint8 [N, H, W, 3], got {images.dtype} {images.shape}")
        n = len(images)
        names = [str(x) for x in data["names"]] if "names" in data.files else [str(i) for i in range(n)]
        texts = [str(x) for x in data["texts"]] if "texts" in data.files else [""] * n
    if len(names) != n or len(texts) != n:
        raise CerlError(f"{path}: names/texts must have one entry per image ({n})")
    if len(set(names)) != n:
        raise CerlError(f"{path}: names: frame names repeat")
    return names, list(images), texts
