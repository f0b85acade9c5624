"""torch -> ONNX: onnxruntime matches torch, dynamic batch, metadata, one file, clear errors."""

from __future__ import annotations

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from tests.helpers.export_fixtures import IMAGE_SIZE, TASK, make_checkpoint, real_images, shared_export

import cerl_deploy
from exporters.onnx_export import (METADATA_KEYS, ExportError, check_onnx, exported_parameter_count, load_onnx,
                                   read_metadata)
from exporters.parity import check_parity, session


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    return shared_export(tmp_path_factory)


@pytest.fixture(scope="module")
def images():
    return real_images(24)


@pytest.mark.parametrize("batch", [1, 5])
def test_onnxruntime_matches_torch(exported, images, batch):
    ck, path = exported
    x = images[:batch]
    got = session(path).run(None, {"images": x})[0]
    with torch.no_grad():
        want = ck.model.probs(torch.from_numpy(x)).numpy()
    assert got.shape == (batch, len(ck.vocabulary)) and got.dtype == np.float32
    assert np.abs(got - want).max() <= 1e-5
    assert ((got >= 0.5) == (want >= 0.5)).all()


def test_decisions_are_not_all_ties(exported, images):
    ck, _ = exported
    with torch.no_grad():
        p = ck.model.probs(torch.from_numpy(images)).numpy()
    assert np.abs(p - 0.5).min() > 1e-4
    assert 0 < (p >= 0.5).mean() < 1


def test_parity_report_passes(exported, images):
    ck, path = exported
    report = check_parity(ck.model, path, images)
    assert report.passed, report.line()
    assert report.samples == len(images) and report.pairs == len(images) * len(ck.vocabulary)
    assert report.max_abs_diff <= 1e-5 and report.decision_agreement == 1.0
    assert "max |p_onnx - p_torch|" in report.line() and "100.00%" in report.line()


def test_parity_catches_a_different_model(exported, images):
    _, path = exported
    other = make_checkpoint(seed=1)
    report = check_parity(other.model, path, images)
    assert not report.passed and report.max_abs_diff > 1e-3


def test_graph_signature(exported):
    ck, path = exported
    model = onnx.load(str(path))
    (inp,), (out,) = model.graph.input, model.graph.output
    assert inp.name == "images" and inp.type.tensor_type.elem_type == onnx.TensorProto.UINT8
    dims = [d.dim_param or d.dim_value for d in inp.type.tensor_type.shape.dim]
    assert dims == ["batch", IMAGE_SIZE, IMAGE_SIZE, 3]
    assert out.name == "probs" and out.type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    assert [d.dim_param or d.dim_value for d in out.type.tensor_type.shape.dim] == ["batch", len(ck.vocabulary)]
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 18
    onnx.checker.check_model(model, full_check=True)


def test_metadata(exported):
    ck, path = exported
    meta = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).get_modelmeta().custom_metadata_map
    assert {f"cerl.{k}" for k in METADATA_KEYS} <= set(meta)
    assert meta == {k: v for k, v in read_metadata(path).items()}
    assert meta["cerl.format_version"] == "1"
    assert json.loads(meta["cerl.vocabulary"]) == list(ck.vocabulary)
    assert meta["cerl.image_size"] == str(IMAGE_SIZE)
    assert meta["cerl.task"] == TASK
    assert meta["cerl.tree_sha256"] == ck.tree.sha256
    assert meta["cerl.method"] == "untrained"
    assert meta["cerl.parameter_count"] == str(exported_parameter_count(ck.model))
    assert meta["cerl.package_version"] == cerl_deploy.__version__
    assert meta["cerl.export_time"] == "2025-01-02T03:04:05Z"
    assert meta["cerl.precision"] == "fp32"


def test_parameter_count_excludes_the_critic_and_matches_table_3():
    from training.model import ClassifierConfig, ConditionClassifier

    model = ConditionClassifier(ClassifierConfig(vocab_size=16, image_size=128))
    assert exported_parameter_count(model) == 6_600_290  # the paper's Table 3 network


def test_one_self_contained_file(exported):
    _, path = exported
    assert sorted(p.name for p in path.parent.iterdir()) == ["model.onnx"]
    model = onnx.load(str(path), load_external_data=False)
    assert not any(t.data_location == onnx.TensorProto.EXTERNAL for t in model.graph.initializer)
    assert path.stat().st_size > exported_parameter_count(make_checkpoint().model) * 4


def test_runtime_condition_model_loads_it(exported, images):
    from cerl_deploy.condition_model import ConditionModel

    ck, path = exported
    cm = ConditionModel.load(path)
    assert cm.vocabulary == tuple(ck.vocabulary) and cm.image_size == IMAGE_SIZE
    with torch.no_grad():
        want = ck.model.probs(torch.from_numpy(images[:3])).numpy()
    assert np.abs(cm.probs(images[:3]) - want).max() <= 1e-5


@pytest.mark.parametrize("content", [b"", b"this is not protobuf \xff\xfe\x00garbage" * 10])
def test_corrupt_onnx_is_one_clear_line(tmp_path, content):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(content)
    for fn in (check_onnx, read_metadata, load_onnx):
        with pytest.raises(ExportError) as exc:
            fn(bad)
        assert "\n" not in str(exc.value) and str(bad) in str(exc.value)


def test_truncated_onnx_is_refused(exported, tmp_path):
    _, path = exported
    bad = tmp_path / "truncated.onnx"
    bad.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ExportError) as exc:
        check_onnx(bad)
    assert "\n" not in str(exc.value)
    with pytest.raises(ExportError):
        session(bad)


def test_missing_onnx(tmp_path):
    with pytest.raises(ExportError, match="no such file"):
        check_onnx(tmp_path / "absent.onnx")


def test_signature_check_rejects_a_foreign_graph(tmp_path):
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 3])
    graph = helper.make_graph([helper.make_node("Relu", ["x"], ["y"])], "g", [x], [y])
    path = tmp_path / "foreign.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]), str(path))
    with pytest.raises(ExportError, match="expected one input 'images'"):
        check_onnx(path)
