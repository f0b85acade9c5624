"""Loading exported models: the metadata contract and every way a file can be unusable."""

import json

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from cerl_deploy.condition_model import ConditionModel, ModelError, ModelMetadata
from tests.helpers.toy_onnx import metadata_for, toy_model, toy_probs, toy_weights, write_toy_model

VOCAB = ["Is it red?", "Is it dark?", "Is there a square?"]


def test_metadata_and_probs(tmp_path):
    path = write_toy_model(tmp_path / "m.onnx", VOCAB, 24, task="numberline", precision="int8",
                           parameter_count="12", tree_sha256="ab" * 32)
    model = ConditionModel.load(path)
    meta = model.metadata
    assert meta.vocabulary == tuple(VOCAB) and meta.image_size == 24 and meta.task == "numberline"
    assert meta.precision == "int8" and meta.parameter_count == 12 and meta.tree_sha256 == "ab" * 32
    assert model.image_shape == (24, 24, 3) and model.input_name == "images" and model.output_name == "probs"
    x = np.random.default_rng(0).integers(0, 256, (5, 24, 24, 3), dtype=np.uint8)
    np.testing.assert_allclose(model.probs(x), toy_probs(x, *toy_weights(3)), atol=1e-6)
    assert model.probs(x[0]).shape == (1, 3)
    assert json.loads(json.dumps(meta.to_dict()))["vocabulary"] == VOCAB


def test_loads_from_bytes(tmp_path):
    data = toy_model(VOCAB, 16).SerializeToString()
    model = ConditionModel.load(data, source="bundle.cerl:model.onnx")
    assert model.source == "bundle.cerl:model.onnx" and model.vocabulary == tuple(VOCAB)


def test_large_bytes_go_through_a_temporary_file_that_is_removed(tmp_path, monkeypatch):
    import tempfile

    import cerl_deploy.condition_model as cm

    monkeypatch.setattr(cm, "SPILL_BYTES", 0)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    model = ConditionModel.load(toy_model(VOCAB, 16).SerializeToString(), source="b.cerl:model.onnx")
    assert model.vocabulary == tuple(VOCAB)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ModelError, match="b.cerl:model.onnx: not a loadable ONNX model"):
        ConditionModel.load(b"garbage" * 10, source="b.cerl:model.onnx")
    assert list(tmp_path.iterdir()) == []


def one_line(exc_info):
    msg = str(exc_info.value)
    assert "\n" not in msg and "Traceback" not in msg
    return msg


def test_missing_file(tmp_path):
    with pytest.raises(ModelError) as err:
        ConditionModel.load(tmp_path / "nope.onnx")
    assert one_line(err) == f"{tmp_path / 'nope.onnx'}: no such file"


@pytest.mark.parametrize("content", [b"", b"not an onnx file at all \x00\xff" * 10])
def test_corrupt_file(tmp_path, content):
    path = tmp_path / "bad.onnx"
    path.write_bytes(content)
    with pytest.raises(ModelError) as err:
        ConditionModel.load(path)
    msg = one_line(err)
    assert msg.startswith(f"{path}: ") and ("not a loadable ONNX model" in msg or "empty file" in msg)


def test_truncated_file(tmp_path):
    data = toy_model(VOCAB, 16).SerializeToString()
    path = tmp_path / "cut.onnx"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelError, match="not a loadable ONNX model"):
        ConditionModel.load(path)


def test_directory(tmp_path):
    with pytest.raises(ModelError, match="is a directory"):
        ConditionModel.load(tmp_path)


def test_no_metadata(tmp_path):
    path = tmp_path / "plain.onnx"
    path.write_bytes(toy_model(VOCAB, 16, with_metadata=False).SerializeToString())
    with pytest.raises(ModelError) as err:
        ConditionModel.load(path)
    msg = one_line(err)
    assert "lacks the metadata cerl.format_version, cerl.vocabulary, cerl.image_size" in msg
    assert "was it written by cerl-export?" in msg


@pytest.mark.parametrize("change,expected", [
    ({"cerl.format_version": "2"}, "cerl.format_version is '2', this runtime reads '1'"),
    ({"cerl.vocabulary": "[not json"}, "cerl.vocabulary is not valid JSON"),
    ({"cerl.vocabulary": json.dumps({"a": 1})}, "cerl.vocabulary: the vocabulary must be a non-empty list"),
    ({"cerl.vocabulary": json.dumps(["a", "a", "b"])}, "lists the query 'a' twice"),
    ({"cerl.image_size": "big"}, "cerl.image_size must be an integer from 1 to 2048"),
    ({"cerl.image_size": "20"}, "has shape ['batch', 16, 16, 3] but cerl.image_size is 20"),
    ({"cerl.vocabulary": json.dumps(["a", "b"])}, "'probs' has 3 columns but cerl.vocabulary lists 2"),
])
def test_bad_metadata(tmp_path, change, expected):
    meta = metadata_for(VOCAB, 16)
    meta.update(change)
    path = tmp_path / "m.onnx"
    path.write_bytes(toy_model(VOCAB, 16, metadata=meta).SerializeToString())
    with pytest.raises(ModelError) as err:
        ConditionModel.load(path)
    assert expected in one_line(err)


def test_partial_metadata_names_what_is_missing(tmp_path):
    meta = metadata_for(VOCAB, 16)
    del meta["cerl.image_size"]
    path = tmp_path / "m.onnx"
    path.write_bytes(toy_model(VOCAB, 16, metadata=meta).SerializeToString())
    with pytest.raises(ModelError) as err:
        ConditionModel.load(path)
    msg = one_line(err)
    assert msg.endswith("lacks the metadata cerl.image_size")


def test_wrong_signature(tmp_path):
    graph = helper.make_graph(
        [helper.make_node("Sigmoid", ["images"], ["probs"])], "g",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, ["batch", 3])],
        [helper.make_tensor_value_info("probs", TensorProto.FLOAT, ["batch", 3])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 9
    helper.set_model_props(model, metadata_for(VOCAB, 16))
    path = tmp_path / "float.onnx"
    path.write_bytes(model.SerializeToString())
    with pytest.raises(ModelError, match=r"input 'images' is tensor\(float\)"):
        ConditionModel.load(path)


def test_dynamic_output_checked_at_warmup(tmp_path):
    """A declared-symbolic output width is still checked against the vocabulary (statically or by the warm-up run)."""
    model = toy_model(VOCAB, 16)
    model.graph.output[0].type.tensor_type.shape.dim[1].dim_param = "V"
    meta = {p.key: p.value for p in model.metadata_props}
    meta["cerl.vocabulary"] = json.dumps(VOCAB + ["extra"])
    del model.metadata_props[:]
    helper.set_model_props(model, meta)
    onnx.checker.check_model(model)
    path = tmp_path / "m.onnx"
    path.write_bytes(model.SerializeToString())
    with pytest.raises(ModelError, match=r"has 3 columns but cerl.vocabulary lists 4|came out float32\[1, 3\]"):
        ConditionModel.load(path)


def test_metadata_parse_directly():
    meta = ModelMetadata.parse(metadata_for(["q"], 8), "x")
    assert meta.format_version == "1" and meta.method == "toy"
