"""Frames of any size: the one resize used in training and deployment (numpy only).

## The resize (``area``)
:func:`resize_image` maps an ``[H, W, 3]`` uint8 frame to ``size`` x ``size`` by area averaging:
output pixel ``(r, c)`` is the mean of the input over the rectangle
``[r * H / size, (r + 1) * H / size) x [c * W / size, (c + 1) * W / size)``, each input pixel
weighted by the part of it inside (fractions where the rectangle cuts a pixel), rounded half up to
uint8. It is computed exactly: in units of ``1 / (H * W)`` every weight is an integer
(:func:`area_weights`), so the weighted sum is an integer, summed in float64 without rounding
error, and the rounding is integer division: ``floor((2 * sum + H * W) / (2 * H * W))``. Any
implementation that follows these steps gives the same bytes (the exported ONNX graph does, with
``cerl-export --input-size``: :mod:`exporters.resize_graph`). It is separable (rows, then columns),
deterministic and needs numpy only, so the runtime applies exactly the training-side function to camera frames
(:meth:`cerl_deploy.condition_model.ConditionModel.check_images`) and own envs
(:mod:`cerl_deploy.tasks.custom_env`) and recorded frames use it too. A frame already at ``size`` is
unchanged. Non-square frames are squeezed, not cropped (the aspect ratio changes).

## Recorded frames (:mod:`cerl_deploy.tasks.recorded_frames`)
:func:`~cerl_deploy.tasks.recorded_frames.load_frames` reads a folder of PNG / JPEG files (sorted by name) or an ``.npz`` with a
uint8 ``images`` array ``[N, H, W, 3]`` (optional ``names`` and ``texts`` string arrays). A folder
may hold ``frames.jsonl``, one JSON object per line ``{"file": "0001.png", "text": "..."}``: the
context text of that frame for VLM prompts (frames it does not name get ``""``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from cerl_deploy import MAX_IMAGE_SIZE
from cerl_deploy.errors import CerlError

RESIZE = "area"
"""The resize policy's name (what ``cerl.resize`` and the run folders record)."""


@lru_cache(maxsize=64)
def area_weights(src: int, dst: int) -> np.ndarray:
    """int64 ``[dst, src]``: ``src`` times the share of input pixel ``i`` in output pixel ``j``.

    Output pixel ``j`` covers ``[j * src, (j + 1) * src)`` and input pixel ``i`` covers
    ``[i * dst, (i + 1) * dst)`` in units of ``1 / dst`` of an input pixel; the weight is their
    overlap, an integer. Every row sums to ``src``.
    """
    out = np.arange(dst, dtype=np.int64)[:, None] * src
    pixels = np.arange(src, dtype=np.int64)[None, :] * dst
    weights = np.clip(np.minimum(out + src, pixels + dst) - np.maximum(out, pixels), 0, None)
    weights.setflags(write=False)  # cached and shared
    return weights


def resize_image(frame: np.ndarray, size: int) -> np.ndarray:
    """``frame`` (uint8 ``[H, W, 3]``) as ``size`` x ``size`` by area averaging (module docstring)."""
    h, w = frame.shape[:2]
    if h == size and w == size:
        return np.ascontiguousarray(frame, dtype=np.uint8)
    rows, cols = area_weights(h, size).astype(np.float64), area_weights(w, size).astype(np.float64)
    # Integers below 2**53 all the way (at most 255 * H * W): float64 sums them exactly in any order.
    by_rows = (rows @ frame.reshape(h, w * 3).astype(np.float64)).reshape(size, w, 3)
    total = (cols @ by_rows).astype(np.int64)  # [size, W] @ [size, W, 3] -> [size, size, 3]
    return ((2 * total + h * w) // (2 * h * w)).astype(np.uint8)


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


# --- the resize inside an exported graph (``cerl.resize``) -------------------------------------------
@dataclass(frozen=True)
class GraphResize:
    """An exported graph that resizes its input itself (``cerl-export --input-size HxW``).

    The graph takes uint8 ``[batch, H, W, 3]`` camera frames (``source`` = ``(H, W)``) and brings
    them to the model's ``target`` = ``(S, S)`` by :func:`resize_image`'s exact steps, so a reader
    in any language feeds frames as they come. Recorded in the model's metadata as ``cerl.resize``,
    ``{"method": "area", "from": [H, W], "to": [S, S]}``, and in a bundle's ``info.resize``.
    """

    method: str
    source: tuple[int, int]
    target: tuple[int, int]

    def to_dict(self) -> dict:
        return {"method": self.method, "from": list(self.source), "to": list(self.target)}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), separators=(",", ":"))

    def line(self) -> str:
        (h, w), (th, tw) = self.source, self.target
        return f"{self.method} resize {h}x{w} -> {th}x{tw} inside the graph"

    @classmethod
    def parse(cls, value: Any, where: str, image_size: int) -> "GraphResize":
        """``cerl.resize`` (JSON text or its dict) of a model taking ``image_size`` x ``image_size``."""
        if isinstance(value, str):
            try:
                value = json.loads(value)
            except json.JSONDecodeError as exc:
                raise CerlError(f"{where}: not JSON ({exc.msg})") from None
        expected = '{"method": "area", "from": [H, W], "to": [S, S]}'
        if not isinstance(value, dict) or value.get("method") != RESIZE or set(value) != {"method", "from", "to"}:
            raise CerlError(f"{where}: expected {expected}, got {str(value)[:80]!r}")
        sizes = [value["from"], value["to"]]
        if not all(isinstance(s, list) and len(s) == 2 and all(type(v) is int and 1 <= v <= MAX_IMAGE_SIZE for v in s)
                   for s in sizes):
            raise CerlError(f"{where}: 'from' and 'to' must be [height, width] integers from 1 to {MAX_IMAGE_SIZE}")
        if value["to"] != [image_size, image_size]:
            raise CerlError(f"{where}: resizes to {value['to']}, but cerl.image_size is {image_size}")
        return cls(RESIZE, tuple(value["from"]), tuple(value["to"]))


def parse_input_size(text: str) -> tuple[int, int]:
    """``HxW`` (or ``N`` for a square) as ``(H, W)``; a :class:`CerlError` line otherwise."""
    parts = text.lower().split("x")
    if len(parts) not in (1, 2) or not all(p.strip().isdigit() for p in parts):
        raise CerlError(f"--input-size {text!r}: expected HEIGHTxWIDTH, e.g. 480x640")
    h, w = (int(p) for p in (parts * 2)[:2])
    if not (1 <= h <= MAX_IMAGE_SIZE and 1 <= w <= MAX_IMAGE_SIZE):
        raise CerlError(f"--input-size {text!r}: each side must be from 1 to {MAX_IMAGE_SIZE}")
    return h, w
