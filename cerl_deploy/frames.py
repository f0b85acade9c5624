"""Frames of any size: the one resize used in training and deployment (numpy only).

## The resize (``area``)
:func:`resize_image` maps an ``[H, W, 3]`` uint8 frame to ``size`` x ``size`` by area averaging:
output pixel ``(r, c)`` is the mean of the input over the rectangle
``[r * H / size, (r + 1) * H / size) x [c * W / size, (c + 1) * W / size)``, each input pixel
weighted by the part of it inside (fractions where the rectangle cuts a pixel), computed in float64
and rounded half up to uint8. It is separable (rows, then columns), deterministic and needs numpy
only, so the runtime applies exactly the training-side function to camera frames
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

from functools import lru_cache

import numpy as np

from cerl_deploy.errors import CerlError

RESIZE = "area"
"""The resize policy's name (what ``cerl.resize`` and the run folders record)."""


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
