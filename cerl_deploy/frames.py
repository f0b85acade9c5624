"""Frames of any size: the one resize used in training and deployment, and recorded frames on disk.

## The resize (``area``)
:func:`resize_image` maps an ``[H, W, 3]`` uint8 frame to ``size`` x ``size`` by area averaging:
output pixel ``(r, c)`` is the mean of the input over the rectangle
``[r * H / size, (r + 1) * H / size) x [c * W / size, (c + 1) * W / size)``, each input pixel
weighted by the part of it inside (fractions where the rectangle cuts a pixel), computed in float64
and rounded half up to uint8. It is separable (rows, then columns), deterministic and needs numpy
only, so the runtime applies exactly the training-side function to camera frames
(:meth:`cerl_deploy.condition_model.ConditionModel.check_images`) and own envs
(:mod:`cerl_deploy.custom_env`) and recorded frames use it too. A frame already at ``size`` is
unchanged. Non-square frames are squeezed, not cropped (the aspect ratio changes).

## Recorded frames
:func:`load_frames` reads a folder of PNG / JPEG files (sorted by name) or an ``.npz`` with a
uint8 ``images`` array ``[N, H, W, 3]`` (optional ``names`` and ``texts`` string arrays). A folder
may hold ``frames.jsonl``, one JSON object per line ``{"file": "0001.png", "text": "..."}``: the
context text of that frame for VLM prompts (frames it does not name get ``""``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from cerl_deploy.errors import CerlError

RESIZE = "area"
"""The resize policy's name (what ``cerl.resize`` and the run folders record)."""
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
CONTEXT_FILE = "frames.jsonl"


@lru_cache(maxsize=64)
def _area_weights(src: int, dst: int) -> np.ndarray:
    """``[dst, src]``: the share of input pixel ``i`` in output pixel ``j`` (rows sum to 1)."""
    edges = np.arange(dst + 1, dtype=np.float64) * (src / dst)
    left, right = edges[:-1, None], edges[1:, None]
    pixels = np.arange(src, dtype=np.float64)[None, :]
    overlap = np.clip(np.minimum(right, pixels + 1) - np.maximum(left, pixels), 0.0, None)
    return overlap / overlap.sum(axis=1, keepdims=True)


def resize_image(frame: np.ndarray, size: int) -> np.ndarray:
    """``frame`` (uint8 ``[H, W, 3]``) as ``size`` x ``size`` by area averaging (module docstring)."""
    h, w = frame.shape[:2]
    if h == size and w == size:
        return np.ascontiguousarray(frame, dtype=np.uint8)
    rows, cols = _area_weights(h, size), _area_weights(w, size)
    out = np.einsum("rh,hwc,sw->rsc", rows, frame.astype(np.float64), cols, optimize=True)
    return np.floor(out + 0.5).clip(0, 255).astype(np.uint8)


def resize_batch(images: np.ndarray, size: int) -> np.ndarray:
    """:func:`resize_image` over a batch ``[B, H, W, 3]``."""
    return np.stack([resize_image(image, size) for image in images])


RESIZE_POLICIES = ("none", RESIZE)


def check_resize(policy: str) -> str:
    """``policy`` if it is one of :data:`RESIZE_POLICIES`; a :class:`CerlError` otherwise."""
    if policy not in RESIZE_POLICIES:
        raise CerlError(f"unknown resize policy {policy!r}; expected one of {', '.join(RESIZE_POLICIES)}")
    return policy


def resize_frames(images: np.ndarray, size: int, policy: str = RESIZE) -> np.ndarray:
    """A frame ``[H, W, 3]`` or batch ``[B, H, W, 3]`` at ``size`` x ``size`` (``policy`` ``area``);
    anything else is returned as it is (the caller's checks name what is wrong with it)."""
    if check_resize(policy) != RESIZE:
        return images
    if images.ndim == 3 and images.shape[2] == 3 and min(images.shape[:2]) > 0:
        return resize_image(images, size)
    if images.ndim == 4 and images.shape[3] == 3 and len(images) and min(images.shape[1:3]) > 0:
        return resize_batch(images, size)
    return images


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
    for number, line in enumerate(file.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as exc:
            raise CerlError(f"{file}:{number}: not JSON ({exc.msg})") from None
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
