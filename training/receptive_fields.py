"""Table 3's convolutions on each distinct receptive field once (the same numbers, less arithmetic).

Each output of Table 3's second convolution sees one 9x9 pixel window of the image (the first
convolution's 3x3 stride-3 cells, three by three), and it is the same function of that window
wherever the window lies. Rendered task frames are tiles on a grid: across a minibatch of 230
distinct FrozenLake 4x4 frames (83,030 windows) about 1,100 windows are distinct. So the two
convolutions run on the distinct windows only, as a batch of ``[u, 3, 9, 9]`` images, and a
gather puts each window's 64 features back at every place it occurs; the gather's backward sums
the gradients of the places that share a window. The linear layer after the feature map is the
same layer with its input columns in the map's order, so the loss and its gradients are those of
the plain encoder up to float summation order, and checkpoints and exported models do not change.

Finding the distinct windows exactly, without comparing 243-byte rows: every 3x3 cell (27 bytes)
gets an id from a 64-bit hash, checked against the cells' bytes (a collision falls back to the
plain encoder); three ids side by side make a row id, three row ids one above the other make a
window id, each step an exact integer key (ids < 2^21, so three of them fit in 63 bits).

CPU only: on a GPU the plain convolutions are cheap and finding the windows would wait on the
device at every step.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

PAYING_SHARE = 0.25
"""Use the distinct windows when there are at most this share of all windows: a window costs 9
first-layer positions against about 1.2 in the whole image, so few repeats do not pay."""
# A cell's 27 bytes, zero-padded to four 64-bit words, hash to sum(word * odd multiplier) mod 2^64
# (odd: each product is a bijection of its word).
_CELL_HASH = torch.randint(-2**62, 2**62, (4,), generator=torch.Generator().manual_seed(20261222), dtype=torch.int64) | 1
_MAX_IDS = 1 << 21


def _ids(keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Dense ids of ``keys`` (any shape), the flat index of one occurrence of each id, and the count."""
    unique, ids = torch.unique(keys.reshape(-1), return_inverse=True)
    # Which duplicate index scatter_ keeps is unspecified; any occurrence serves, all are equal.
    one = torch.empty(len(unique), dtype=torch.int64).scatter_(0, ids, torch.arange(ids.numel()))
    return ids.view(keys.shape), one, len(unique)


def distinct_windows(images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
    """uint8 ``[n, S, S, 3]`` -> (windows uint8 ``[u, 3, 9, 9]``, ``ids`` int64 ``[n, B, B]``) with
    ``windows[ids[f, i, j]]`` the window under output (i, j) of image f (B = the second
    convolution's side); ``None`` where half the cells or more are distinct, a cell hash collides
    or the ids outgrow their keys."""
    n, side = images.shape[0], images.shape[1]
    a = (side - 3) // 3 + 1  # the first convolution's side
    cells = images[:, :3 * a, :3 * a, :].reshape(n, a, 3, a, 3, 3).permute(0, 1, 3, 2, 4, 5).reshape(-1, 27)
    words = torch.zeros(len(cells), 32, dtype=torch.uint8)
    words[:, :27] = cells
    cell_ids, one, count = _ids((words.view(torch.int64) * _CELL_HASH).sum(1))  # 4 words, not 27 bytes
    if count > len(cells) // 2 or count >= _MAX_IDS or not torch.equal(cells[one][cell_ids], cells):
        return None  # cells that hardly repeat (photographs) make windows that do not
    cell_ids = cell_ids.view(n, a, a)
    row_ids, _, rows = _ids((cell_ids[:, :, :-2] * count + cell_ids[:, :, 1:-1]) * count + cell_ids[:, :, 2:])
    if rows >= _MAX_IDS:
        return None
    ids, one, _ = _ids((row_ids[:, :-2] * rows + row_ids[:, 1:-1]) * rows + row_ids[:, 2:])
    b = a - 2
    image, place = one // (b * b), one % (b * b)
    per_place = images.permute(0, 3, 1, 2).unfold(2, 9, 3).unfold(3, 9, 3)  # [n, 3, b, b, 9, 9], a view
    return per_place[image, :, place // b, place % b], ids


def encode_table3(encoder: nn.Sequential, images: torch.Tensor) -> torch.Tensor | None:
    """Table 3's encoder (``model.build_image_encoder``) on uint8 ``[n, S, S, 3]`` images through
    their distinct windows; ``None`` where that does not pay (the caller runs the plain encoder)."""
    found = distinct_windows(images)
    if found is None:
        return None
    windows, ids = found
    if len(windows) > PAYING_SHARE * ids.numel():
        return None
    conv1, relu1, conv2, relu2, _, linear = encoder
    per_window = relu2(conv2(relu1(conv1(windows.float().div(255.0))))).flatten(1)  # [u, 64]
    n, b, channels = ids.shape[0], ids.shape[1], per_window.shape[1]
    # embedding: a gather whose backward sums each window's places in a fixed order (indexing's
    # backward, an accumulating index_put_, sums them in an order that varies between runs).
    feature_map = F.embedding(ids.reshape(-1), per_window).view(n, b * b * channels)  # (row, column, channel)
    # Flatten's order is (channel, row, column): permuting the weight's columns into the map's
    # order moves 4 bytes per weight instead of 4 per feature of every image.
    weight = linear.weight.view(-1, channels, b, b).permute(0, 2, 3, 1).reshape(linear.weight.shape[0], -1)
    return F.linear(feature_map, weight, linear.bias)
