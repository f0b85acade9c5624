"""``Runtime.load`` on ``.cerl`` bundles, ``cerl-run --bundle``, a tampered bundle, and the real exporter."""

import importlib.util
import zipfile

import numpy as np
import pytest
from click.testing import CliRunner

from cerl_deploy.bundle import BundleError, write_bundle
from cerl_deploy.cli.run import main
from cerl_deploy.condition_model import ModelError
from cerl_deploy.runtime import Runtime
from cerl_deploy.tree import TreeSpec
from tests.helpers.trees import TREES
from tests.helpers.toy_onnx import toy_model

SIDE = 32
NUMBERLINE = TREES / "numberline.json"


def make_bundle(path, spec, *, vocabulary=None, model_vocab=None, task="numberline"):
    vocabulary = list(vocabulary or spec.vocabulary)
    onnx_bytes = toy_model(model_vocab or vocabulary, SIDE, task=task, tree_sha256=spec.sha256).SerializeToString()
    write_bundle(path, tree_json=spec.canonical_json(), vocabulary=vocabulary, model_onnx=onnx_bytes,
                 info={"precision": "fp32", "task": task})
    return path


def tamper(src, dst, member, change):
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info)
            zout.writestr(info, change(data) if info.filename == member else data)
    return dst


def test_load_bundle_and_step(tmp_path):
    spec = TreeSpec.load(NUMBERLINE)
    path = make_bundle(tmp_path / "nl.cerl", spec)
    rt = Runtime.load(path)
    assert rt.tree.sha256 == spec.sha256 and rt.tree_matches_model
    assert rt.model.source == f"{path}:model.onnx"
    x = np.random.default_rng(0).integers(0, 256, (4, SIDE, SIDE, 3), dtype=np.uint8)
    ref = Runtime.from_files(tree=spec, model=toy_model(spec.vocabulary, SIDE).SerializeToString())
    assert rt.act_batch(x) == ref.act_batch(x)


def test_cli_bundle(tmp_path):
    path = make_bundle(tmp_path / "nl.cerl", TreeSpec.load(NUMBERLINE))
    result = CliRunner().invoke(main, ["--bundle", str(path), "--episodes", "2"])
    assert result.exit_code == 0, result.output
    assert result.output.startswith(f"numberline | tree {path}:tree | model {path} (fused)")
    assert "decision accuracy" in result.output


@pytest.mark.parametrize("member", ["model.onnx", "tree.json"])
def test_tampered_bundle_is_one_line_exit_2(tmp_path, member):
    good = make_bundle(tmp_path / "good.cerl", TreeSpec.load(NUMBERLINE))
    bad = tamper(good, tmp_path / "bad.cerl", member, lambda b: b.replace(b"target", b"tarjet") if member == "tree.json"
                 else b[:-4] + bytes(4))
    with pytest.raises(BundleError, match="sha256 mismatch"):
        Runtime.load(bad)
    result = CliRunner().invoke(main, ["--bundle", str(bad)])
    assert result.exit_code == 2 and isinstance(result.exception, SystemExit)
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"Error: {bad}: {member}: sha256 mismatch"), result.output


def test_bundle_whose_vocabulary_differs_from_its_model(tmp_path):
    spec = TreeSpec.load(NUMBERLINE)
    path = make_bundle(tmp_path / "x.cerl", spec, model_vocab=list(reversed(spec.vocabulary)))
    with pytest.raises(ModelError, match="bundle's vocabulary differs"):
        Runtime.load(path)


def test_missing_bundle(tmp_path):
    result = CliRunner().invoke(main, ["--bundle", str(tmp_path / "none.cerl")])
    assert result.exit_code == 2 and "no such file" in result.output


HAVE_EXPORTER = all(importlib.util.find_spec(m) is not None for m in ("torch", "exporters.onnx_export"))


@pytest.mark.skipif(not HAVE_EXPORTER, reason="needs torch and the exporters package")
def test_real_exporter_on_an_untrained_classifier(tmp_path):
    import torch

    from exporters.onnx_export import export_onnx
    from training.checkpoint import Checkpoint
    from training.model import ClassifierConfig, ConditionClassifier

    spec = TreeSpec.load(TREES / "frozenlake.json")
    torch.manual_seed(0)
    model = ConditionClassifier(ClassifierConfig(vocab_size=len(spec.vocabulary), image_size=SIDE)).eval()
    vocab = tuple(reversed(spec.vocabulary))  # the runtime must match by text, not position
    ckpt = Checkpoint(model=model, vocabulary=vocab, tree=spec, task="frozenlake-4x4", method="untrained")
    onnx_path = tmp_path / "m.onnx"
    export_onnx(ckpt, onnx_path)
    rt = Runtime.from_files(tree=spec, model=onnx_path)
    assert rt.model.metadata.task == "frozenlake-4x4" and rt.tree_matches_model
    x = np.random.default_rng(1).integers(0, 256, (16, SIDE, SIDE, 3), dtype=np.uint8)
    with torch.inference_mode():
        expected = model.probs(torch.from_numpy(x)).numpy()[:, [vocab.index(q) for q in spec.vocabulary]]
    np.testing.assert_allclose(rt.probs(x), expected, atol=1e-5)
    lazy = rt.fork(mode="lazy")
    assert [rt.step(i).trace for i in x] == [lazy.step(i).trace for i in x]

    bundle = tmp_path / "m.cerl"
    write_bundle(bundle, tree_json=spec.canonical_json(), vocabulary=list(vocab), model_onnx=onnx_path.read_bytes())
    assert Runtime.load(bundle).act_batch(x) == rt.act_batch(x)
    result = CliRunner().invoke(main, ["--bundle", str(bundle), "--episodes", "2"])
    assert result.exit_code == 0, result.output
    assert result.output.startswith("frozenlake-4x4 |")
