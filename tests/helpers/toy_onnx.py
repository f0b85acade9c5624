"""Small valid condition models built with ``onnx.helper`` (no torch), following the export contract.

The graph: images uint8 [batch, S, S, 3] -> Cast float -> ReduceMean over H, W -> / 255 ->
MatMul W [3, V] -> Add b [V] -> Sigmoid -> probs float32 [batch, V]. :func:`toy_probs` computes
the same in numpy, so tests know the expected probabilities.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper


def toy_weights(vocab_size: int, seed: int = 0, scale: float = 12.0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    w = (rng.standard_normal((3, vocab_size)) * scale).astype(np.float32)
    b = (-0.5 * w.sum(axis=0) + rng.standard_normal(vocab_size) * 0.3).astype(np.float32)
    return w, b


def toy_probs(images: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    images = images[None] if images.ndim == 3 else images
    mean = images.astype(np.float32).mean(axis=(1, 2)) / 255.0
    return (1.0 / (1.0 + np.exp(-(mean @ w + b)))).astype(np.float32)


def metadata_for(vocabulary, image_size: int, **extra: str) -> dict[str, str]:
    meta = {
        "cerl.format_version": "1",
        "cerl.vocabulary": json.dumps(list(vocabulary)),
        "cerl.image_size": str(image_size),
        "cerl.task": "",
        "cerl.tree_sha256": "",
        "cerl.method": "toy",
        "cerl.parameter_count": "0",
        "cerl.package_version": "0.1.0",
        "cerl.export_time": "2026-01-01T00:00:00Z",
        "cerl.precision": "fp32",
    }
    meta.update({k if k.startswith("cerl.") else f"cerl.{k}": str(v) for k, v in extra.items()})
    return meta


def toy_model(vocabulary, image_size: int = 32, *, seed: int = 0, weights=None, metadata: dict | None = None,
              with_metadata: bool = True, **meta_extra: str) -> onnx.ModelProto:
    v = len(vocabulary)
    w, b = weights if weights is not None else toy_weights(v, seed)
    w = w.astype(np.float32)
    nodes = [
        helper.make_node("Cast", ["images"], ["x"], to=TensorProto.FLOAT),
        helper.make_node("ReduceMean", ["x", "axes"], ["m"], keepdims=0),
        helper.make_node("Mul", ["m", "inv255"], ["ms"]),
        helper.make_node("MatMul", ["ms", "W"], ["z0"]),
        helper.make_node("Add", ["z0", "B"], ["z"]),
        helper.make_node("Sigmoid", ["z"], ["probs"]),
    ]
    inits = [
        numpy_helper.from_array(np.array([1, 2], dtype=np.int64), "axes"),
        numpy_helper.from_array(np.array(1.0 / 255.0, dtype=np.float32), "inv255"),
        numpy_helper.from_array(w, "W"),
        numpy_helper.from_array(b.astype(np.float32), "B"),
    ]
    graph = helper.make_graph(
        nodes, "toy_condition_model",
        [helper.make_tensor_value_info("images", TensorProto.UINT8, ["batch", image_size, image_size, 3])],
        [helper.make_tensor_value_info("probs", TensorProto.FLOAT, ["batch", v])],
        initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)], producer_name="toy")
    model.ir_version = 9
    if with_metadata:
        meta = metadata if metadata is not None else metadata_for(vocabulary, image_size, **meta_extra)
        helper.set_model_props(model, meta)
    onnx.checker.check_model(model)
    return model


def write_toy_model(path: Path, vocabulary, image_size: int = 32, **kwargs) -> Path:
    path = Path(path)
    path.write_bytes(toy_model(vocabulary, image_size, **kwargs).SerializeToString())
    return path
