"""The translation-invariant encoder (``--image-encoder pooled``) exports, quantizes and runs like Table 3's."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tests.helpers.export_fixtures import IMAGE_SIZE, make_checkpoint, real_images

from cerl_deploy.cpu import describe_cpu
from exporters.onnx_export import export_onnx
from exporters.parity import check_parity, onnx_probs, session
from exporters.quantize import op_histogram, quantize_int8
from training.checkpoint import Checkpoint


@pytest.fixture(scope="module")
def pooled(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pooled")
    make_checkpoint(image_encoder="pooled").save(folder / "model.pt")
    ck = Checkpoint.load(folder / "model.pt")  # the encoder survives the checkpoint
    export_onnx(ck, folder / "model.onnx", export_time="2025-01-02T03:04:05Z")
    return ck, folder / "model.onnx"


def test_onnxruntime_matches_torch(pooled):
    ck, path = pooled
    assert ck.model.config.image_encoder == "pooled"
    images = real_images(24)
    report = check_parity(ck.model, path, images)
    assert report.passed and report.max_abs_diff <= 1e-5 and report.decision_agreement == 1.0, report.line()
    with torch.no_grad():
        p = ck.model.probs(torch.from_numpy(images)).numpy()
    assert 0 < (p >= 0.5).mean() < 1  # the decisions compared are not all one answer
    ops = op_histogram(path)
    assert ops.get("MaxPool") == 1 and ops.get("AveragePool") == 1 and ops.get("Conv") == 4


def test_int8_keeps_its_decisions(pooled, tmp_path):
    ck, fp32 = pooled
    int8 = tmp_path / "model.int8.onnx"
    quantize_int8(fp32, int8, real_images(32, seed_base=940_000), image_size=IMAGE_SIZE, vocab_size=len(ck.vocabulary))
    held_out = real_images(48, seed_base=950_000)
    p32, p8 = onnx_probs(session(fp32), held_out), onnx_probs(session(int8), held_out)
    reference = onnx_probs(session(int8, optimize=False), held_out)
    assert ((p8 >= 0.5) == (reference >= 0.5)).mean() >= 0.99, describe_cpu()
    assert ((reference >= 0.5) == (p32 >= 0.5)).mean() >= 0.93
    assert op_histogram(int8).get("QuantizeLinear", 0) > 0
