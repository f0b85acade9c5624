"""The area resize inside the exported graph (``cerl-export --input-size HxW``).

A model is trained at ``S`` x ``S``; a camera gives ``H`` x ``W`` frames. :func:`with_resize` puts
in front of an exported model (fp32 or int8) the nodes that compute
:func:`cerl_deploy.frames.resize_image` exactly, so a C++ or ROS reader feeds camera frames as they
come and gets what training saw::

    images uint8 [batch, H, W, 3]
      -> Transpose [batch, 3, H, W] -> Cast double
      -> MatMul(Ry, .) -> MatMul(., Rx^T)          # integer weights (area_weights): an exact sum
      -> Cast int64 -> (2 * sum + H * W) / (2 * H * W)   # integer division: round half up
      -> Cast uint8 -> Transpose [batch, S, S, 3]   -> the model's own graph

``Ry`` = ``area_weights(H, S)``, ``Rx`` = ``area_weights(W, S)``: the same integers the numpy
function uses, so the two agree bit for bit on the resized frame (the weighted sums are integers
below 2**53, exact in double in any order; the rounding is integer arithmetic). Standard ONNX
operators of opset 18 only. The model keeps its metadata and gains ``cerl.resize``
(:class:`cerl_deploy.frames.GraphResize`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from cerl_deploy.condition_model import INPUT_NAME, META_PREFIX
from cerl_deploy.errors import CerlError
from cerl_deploy.frames import RESIZE, GraphResize, area_weights

PREFIX = "cerl_resize/"
RESIZED = PREFIX + "resized"
"""The name of the resized frames, which the model's own nodes read in place of ``images``."""


def resize_nodes(source: tuple[int, int], size: int) -> tuple[list[onnx.NodeProto], list[onnx.TensorProto]]:
    """Nodes and initializers that map ``images`` uint8 ``[B, H, W, 3]`` to :data:`RESIZED` uint8 ``[B, S, S, 3]``."""
    h, w = source
    name = lambda part: PREFIX + part  # noqa: E731
    initializers = [
        numpy_helper.from_array(area_weights(h, size).astype(np.float64), name("rows")),  # [S, H]
        numpy_helper.from_array(np.ascontiguousarray(area_weights(w, size).T).astype(np.float64), name("cols_t")),  # [W, S]
        numpy_helper.from_array(np.array(2, np.int64), name("two")),
        numpy_helper.from_array(np.array(h * w, np.int64), name("area")),
        numpy_helper.from_array(np.array(2 * h * w, np.int64), name("twice_area")),
    ]
    nodes = [
        helper.make_node("Transpose", [INPUT_NAME], [name("nchw")], perm=[0, 3, 1, 2], name=name("to_nchw")),
        helper.make_node("Cast", [name("nchw")], [name("pixels")], to=TensorProto.DOUBLE, name=name("to_double")),
        helper.make_node("MatMul", [name("rows"), name("pixels")], [name("by_rows")], name=name("rows_matmul")),
        helper.make_node("MatMul", [name("by_rows"), name("cols_t")], [name("sums")], name=name("cols_matmul")),
        helper.make_node("Cast", [name("sums")], [name("sums_int")], to=TensorProto.INT64, name=name("to_int64")),
        helper.make_node("Mul", [name("sums_int"), name("two")], [name("twice")], name=name("twice_sums")),
        helper.make_node("Add", [name("twice"), name("area")], [name("half_up")], name=name("add_half")),
        helper.make_node("Div", [name("half_up"), name("twice_area")], [name("rounded")], name=name("round_half_up")),
        helper.make_node("Cast", [name("rounded")], [name("resized_nchw")], to=TensorProto.UINT8, name=name("to_uint8")),
        helper.make_node("Transpose", [name("resized_nchw")], [RESIZED], perm=[0, 2, 3, 1], name=name("to_nhwc")),
    ]
    return nodes, initializers


def with_resize(model: onnx.ModelProto, source: tuple[int, int]) -> onnx.ModelProto:
    """A copy of ``model`` (the cerl contract, input ``images`` ``[batch, S, S, 3]``) that takes
    ``[batch, H, W, 3]`` frames and area-resizes them first; ``cerl.resize`` records it."""
    meta = {p.key: p.value for p in model.metadata_props}
    if META_PREFIX + "resize" in meta:
        raise CerlError("the model already resizes its input (cerl.resize is set)")
    size = int(meta[META_PREFIX + "image_size"])
    out = onnx.ModelProto()
    out.CopyFrom(model)
    graph = out.graph
    for node in graph.node:  # the model's nodes read the resized frames
        for i, name in enumerate(node.input):
            if name == INPUT_NAME:
                node.input[i] = RESIZED
    nodes, initializers = resize_nodes(source, size)
    old_nodes = list(graph.node)
    del graph.node[:]
    graph.node.extend([*nodes, *old_nodes])
    graph.initializer.extend(initializers)
    dims = graph.input[0].type.tensor_type.shape.dim
    dims[1].dim_value, dims[2].dim_value = source
    resize = GraphResize(RESIZE, tuple(source), (size, size))
    helper.set_model_props(out, {**meta, META_PREFIX + "resize": resize.to_json()})
    out.doc_string = f"{model.doc_string} (after an {resize.line()})".strip()
    return out


def embed_resize(plain: str | Path, dest: str | Path, source: tuple[int, int], *, vocab_size: int) -> onnx.ModelProto:
    """Write ``plain`` (a checked cerl model file) with the resize in front to ``dest``, and check it."""
    from exporters.onnx_export import check_onnx, load_onnx, save_onnx

    model = with_resize(load_onnx(plain), source)
    save_onnx(model, dest)
    size = int({p.key: p.value for p in model.metadata_props}[META_PREFIX + "image_size"])
    return check_onnx(dest, image_size=size, vocab_size=vocab_size, input_hw=source)


def camera_frames(images: np.ndarray, source: tuple[int, int], *, random: int = 0, seed: int = 0) -> np.ndarray:
    """Frames of the camera's size for checks: each real observation (``[N, S, S, 3]``) shown at
    ``H`` x ``W`` by nearest-neighbour indexing (its content, at the camera's resolution), then
    ``random`` frames of uniform noise (every pixel value, no structure to hide behind)."""
    h, w = source
    n, s = len(images), images.shape[1]
    rows = (np.arange(h) * s) // h
    cols = (np.arange(w) * s) // w
    real = images[:, rows][:, :, cols]
    noise = np.random.default_rng(seed).integers(0, 256, (random, h, w, 3), dtype=np.uint8)
    frames = np.concatenate([real, noise]) if n else noise
    return np.ascontiguousarray(frames, dtype=np.uint8)
