"""Sizes read from files are bounded before anything is allocated: an ONNX model's image size,
vocabulary and counts, the CLIs' --image-size, and a bundle member, which is hashed while it is
streamed (a member with a wrong hash is never held whole)."""

import json
import tracemalloc
import zipfile

import pytest
from click.testing import CliRunner

from cerl_deploy import MAX_IMAGE_SIZE
from cerl_deploy.bundle import BundleError, read_bundle, sha256_hex, write_bundle
from cerl_deploy.cli.run import main as run_main
from cerl_deploy.condition_model import ConditionModel, ModelError
from cerl_deploy.tasks import make_env
from cerl_deploy.errors import CerlError
from cerl_deploy.tree import TreeSpec
from tests.helpers.trees import TREES
from tests.helpers.toy_onnx import metadata_for, toy_model

VOCAB = ["Is it red?", "Is it dark?", "Is there a square?"]
MiB = 1 << 20


def model_with(tmp_path, **changes):
    meta = metadata_for(VOCAB, 16)
    meta.update(changes)
    path = tmp_path / "m.onnx"
    path.write_bytes(toy_model(VOCAB, 16, metadata=meta).SerializeToString())
    return path


@pytest.mark.parametrize("size", ["16384", "2049", "0", "-3", "9" * 5000, "1e3", "\u0661\u0666"])
def test_an_image_size_out_of_bounds_is_refused_before_allocating(tmp_path, size):
    path = model_with(tmp_path, **{"cerl.image_size": size})
    tracemalloc.start()
    try:
        with pytest.raises(ModelError, match=f"cerl.image_size must be an integer from 1 to {MAX_IMAGE_SIZE}") as exc:
            ConditionModel.load(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert "\n" not in str(exc.value) and peak < 32 * MiB, peak  # 16384 would be a 768 MiB frame


def test_cerl_run_refuses_a_468_byte_model_asking_for_16384_pixels(tmp_path):
    path = model_with(tmp_path, **{"cerl.image_size": "16384"})
    assert path.stat().st_size < 2048
    result = CliRunner().invoke(run_main, ["--tree", str(TREES / "numberline.json"), "--model", str(path),
                                           "--env", "numberline", "--episodes", "1"])
    assert result.exit_code == 2 and result.output.count("\n") == 1 and "cerl.image_size" in result.output


def test_metadata_counts_and_vocabularies_are_bounded(tmp_path):
    model = ConditionModel.load(model_with(tmp_path, **{"cerl.parameter_count": "9" * 5000}))
    assert model.metadata.parameter_count is None  # provenance that is no count is dropped, not a crash
    with pytest.raises(ModelError, match="queries; at most 65,536"):
        ConditionModel.load(model_with(tmp_path, **{"cerl.vocabulary": json.dumps([f"q{i}" for i in range(70_000)])}))
    with pytest.raises(ModelError, match="cerl.vocabulary is not valid JSON"):
        ConditionModel.load(model_with(tmp_path, **{"cerl.vocabulary": '["a", ' + "9" * 5000 + "]"}))
    with pytest.raises(ModelError, match=r"cerl.vocabulary: \$\[1\]: the query holds a lone surrogate"):
        ConditionModel.load(model_with(tmp_path, **{"cerl.vocabulary": '["a", "\\ud800", "b"]'}))
    with pytest.raises(ModelError, match="metadata 'cerl.task' holds the control character U\\+001B"):
        ConditionModel.load(model_with(tmp_path, **{"cerl.task": "numberline\x1b[2J"}))


def test_image_size_options_and_envs_are_bounded(tmp_path):
    result = CliRunner().invoke(run_main, ["--tree", str(TREES / "numberline.json"), "--env", "numberline",
                                           "--image-size", "100000", "--episodes", "1"])
    assert result.exit_code == 2 and "--image-size" in result.output
    with pytest.raises(CerlError, match="image_size must be from 8 to 2048"):
        make_env("numberline", image_size=16384)


def test_a_huge_member_with_a_wrong_hash_is_refused_in_bounded_memory(tmp_path):
    good = tmp_path / "good.cerl"
    spec = TreeSpec.load(TREES / "numberline.json")
    write_bundle(good, tree_json=spec.canonical_json(), vocabulary=list(spec.vocabulary), model_onnx=b"onnx" * 100)
    bad = tmp_path / "bomb.cerl"
    size = 200 * MiB
    with zipfile.ZipFile(good) as src, zipfile.ZipFile(bad, "w", zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            if info.filename != "model.onnx":
                dst.writestr(info, src.read(info))
        entry = zipfile.ZipInfo("model.onnx")
        entry.compress_type = zipfile.ZIP_DEFLATED
        with dst.open(entry, "w", force_zip64=True) as fh:
            block = bytes(MiB)
            for _ in range(size // MiB):
                fh.write(block)
    assert bad.stat().st_size < 2 * MiB  # a small file that inflates to 200 MiB
    tracemalloc.start()
    try:
        with pytest.raises(BundleError, match="model.onnx: sha256 mismatch") as exc:
            read_bundle(bad)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert "\n" not in str(exc.value)
    assert peak < 16 * MiB, peak  # streamed and hashed: 1 MiB pieces, never the 200 MiB member


def test_a_verified_member_is_read_once_more_and_matches(tmp_path):
    path = tmp_path / "b.cerl"
    spec = TreeSpec.load(TREES / "numberline.json")
    model = bytes(range(256)) * 8192  # 2 MiB: several pieces
    write_bundle(path, tree_json=spec.canonical_json(), vocabulary=list(spec.vocabulary), model_onnx=model)
    bundle = read_bundle(path)
    assert bundle.model_onnx == model and sha256_hex(bundle.model_onnx) == bundle.manifest["members"]["model.onnx"]
