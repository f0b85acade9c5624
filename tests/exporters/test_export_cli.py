"""``cerl-export``: the happy path, and bad inputs as one line with exit code 2 (no traceback)."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile

import pytest
import torch
from click.testing import CliRunner
from export_fixtures import checkpoint_file, shared_export, zip_members, zip_with  # noqa: F401  (fixture)

from cerl_deploy.bundle import read_bundle, write_bundle
from exporters.cli import int8_path_for, main


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def assert_one_line_error(result, *needles):
    assert result.exit_code == 2, result.output
    assert isinstance(result.exception, SystemExit), repr(result.exception)
    lines = result.output.strip().splitlines()
    assert len(lines) == 1, result.output
    assert lines[0].startswith("Error: ") and "Traceback" not in result.output
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def small_bundle(tmp_path_factory):
    """A bundle of the shared small export, written by the library (no CLI export run)."""
    ck, onnx_path = shared_export(tmp_path_factory)
    path = tmp_path_factory.mktemp("bundle") / "small.cerl"
    write_bundle(path, tree_json=ck.tree.canonical_json(), vocabulary=list(ck.vocabulary),
                 model_onnx=onnx_path.read_bytes(), info={"precision": "fp32"})
    return path


@pytest.fixture(scope="module")
def exported_bundle(checkpoint_file, tmp_path_factory):  # noqa: F811
    out = tmp_path_factory.mktemp("cli")
    result = run(checkpoint_file, "-o", out / "m.onnx", "--bundle", out / "m.cerl", "--parity-samples", 12,
                 "--json", out / "report.json")
    return result, out


@pytest.mark.slow
def test_export_writes_verified_model_and_bundle(exported_bundle):
    result, out = exported_bundle
    assert result.exit_code == 0, result.output
    text = result.output
    assert f"wrote {out / 'm.onnx'}" in text and "MiB" in text or "KiB" in text
    assert "onnx.checker (full check): ok" in text
    assert "parity vs torch on 12 observations" in text and "greedy decisions identical 100.00%" in text
    assert "max |p_onnx - p_torch|" in text
    assert f"wrote {out / 'm.cerl'}" in text
    assert sorted(p.name for p in out.iterdir()) == ["m.cerl", "m.onnx", "report.json"]  # no sidecar, no temp
    b = read_bundle(out / "m.cerl")
    assert b.model_onnx == (out / "m.onnx").read_bytes()
    assert b.manifest["info"]["precision"] == "fp32"
    report = json.loads((out / "report.json").read_text())
    assert report["onnx"]["parity"]["passed"] and report["onnx"]["parity"]["max_abs_diff"] <= 1e-5


def test_default_output_is_next_to_the_checkpoint(checkpoint_file):  # noqa: F811
    assert int8_path_for(checkpoint_file.parent / "model.onnx").name == "model.int8.onnx"
    assert int8_path_for(checkpoint_file.parent / "x.bin").name == "x.bin.int8.onnx"


def test_verify_bundle(small_bundle):
    result = run("--verify-bundle", small_bundle)
    assert result.exit_code == 0, result.output
    assert "valid cerl bundle" in result.output and '"cerl-bundle"' in result.output


def test_tampered_bundle_through_the_cli(small_bundle, tmp_path):
    members = zip_members(small_bundle)
    members["tree.json"] = members["tree.json"].replace(b"LEFT", b"UP", 1)
    bad = zip_with(tmp_path / "tampered.cerl", members)
    assert_one_line_error(run("--verify-bundle", bad), "tree.json", "sha256 mismatch")
    members = zip_members(small_bundle)
    members["model.onnx"] = members["model.onnx"][:-3] + b"abc"
    bad = zip_with(tmp_path / "tampered2.cerl", members)
    assert_one_line_error(run("--verify-bundle", bad), "model.onnx", "sha256 mismatch")


def test_dotdot_and_absolute_bundles_through_the_cli(small_bundle, tmp_path):
    for i, name in enumerate(["../../escape.txt", "/tmp/escape.txt"]):
        members = zip_members(small_bundle)
        members[name] = b"x"
        bad = zip_with(tmp_path / f"hostile{i}.cerl", members)
        assert_one_line_error(run("--verify-bundle", bad), name)
    assert not (tmp_path.parent / "escape.txt").exists()


def test_bundle_with_a_foreign_model_through_the_cli(tmp_path):
    ck_tree = '{"type": "action", "name": "a", "function": "LEFT"}'
    bad = tmp_path / "foreign.cerl"
    write_bundle(bad, tree_json=ck_tree, vocabulary=["q"], model_onnx=b"not an onnx model at all")
    assert_one_line_error(run("--verify-bundle", bad), "model.onnx", "not an ONNX model")


def test_not_a_checkpoint(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00\x01 definitely not a torch file")
    assert_one_line_error(run(junk), str(junk), "not a torch checkpoint")


def test_a_bundle_is_not_a_checkpoint(small_bundle):
    assert_one_line_error(run(small_bundle), str(small_bundle))


def test_torch_file_that_is_not_a_cerl_checkpoint(tmp_path):
    path = tmp_path / "weights.pt"
    torch.save({"state_dict": {"w": torch.zeros(2)}}, path)
    assert_one_line_error(run(path), "not a cerl checkpoint")


class NotWeights:
    """A pickled object: weights_only loading must refuse it (it could run code)."""

    def __reduce__(self):
        return (print, ("this must never run",))


def test_pickled_object_is_refused(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"format": "cerl-checkpoint", "payload": NotWeights()}, path)
    line = assert_one_line_error(run(path), "pickled Python objects")
    assert "this must never run" not in line


def test_damaged_cerl_checkpoint(checkpoint_file, tmp_path):  # noqa: F811
    payload = torch.load(checkpoint_file, weights_only=True)
    del payload["state_dict"]["actor.0.weight"]
    path = tmp_path / "damaged.pt"
    torch.save(payload, path)
    assert_one_line_error(run(path), "damaged cerl checkpoint")


def test_truncated_checkpoint(checkpoint_file, tmp_path):  # noqa: F811
    path = tmp_path / "truncated.pt"
    path.write_bytes(checkpoint_file.read_bytes()[:5000])
    assert_one_line_error(run(path), "not a torch checkpoint")


def test_missing_inputs(tmp_path, checkpoint_file):  # noqa: F811
    assert_one_line_error(run(tmp_path / "absent.pt"), "no such file")
    assert_one_line_error(run(), "missing the checkpoint")
    assert_one_line_error(run("--verify-bundle", tmp_path / "absent.cerl"), "no such file")
    assert_one_line_error(run(tmp_path), "directory")
    assert_one_line_error(run(checkpoint_file, "--env", "no-such-task"), "unknown environment")
    assert_one_line_error(run(checkpoint_file, "-o", checkpoint_file), "would overwrite the checkpoint")


def test_corrupt_label_store_falls_back_to_rollouts(checkpoint_file, tmp_path):  # noqa: F811
    from exporters.observations import gather_observations
    from training.checkpoint import Checkpoint

    ck = Checkpoint.load(checkpoint_file)
    (tmp_path / "labels.sqlite").write_bytes(b"not sqlite at all" * 100)
    evaluation, calibration, notes = gather_observations(
        tmp_path / "model.pt", task=ck.task, image_size=32, vocabulary=ck.vocabulary, tree=ck.tree,
        parity_count=5, calibration_count=3)
    assert len(evaluation) == 5 and len(calibration) == 3
    assert notes and "label store not used" in notes[0] and "rollouts" in evaluation.source
    assert evaluation.mask.all()


def test_label_store_is_used_when_present(checkpoint_file, tmp_path):  # noqa: F811
    from export_fixtures import real_images

    from exporters.observations import gather_observations
    from training.checkpoint import Checkpoint
    from training.label_store import LabelStore

    ck = Checkpoint.load(checkpoint_file)
    images = real_images(20, seed_base=930_000)
    store_path = tmp_path / "labels.sqlite"
    _fill_store(LabelStore, store_path, images, ck.vocabulary)
    evaluation, calibration, notes = gather_observations(
        tmp_path / "model.pt", task=ck.task, image_size=32, vocabulary=ck.vocabulary, tree=ck.tree,
        parity_count=100, calibration_count=8)
    assert not notes, notes
    assert "label store" in evaluation.source
    distinct = len({im.tobytes() for im in images})
    assert len(calibration) == min(8, distinct // 2) and len(evaluation) == distinct - len(calibration)
    assert evaluation.mask[:, 0].all() and not evaluation.mask[:, 1:].any()


def _fill_store(LabelStore, path, images, vocabulary):
    """One label (query 0) per image, through the store's own API."""
    from training.experts import ExpertAnswer, LabelRequest

    with LabelStore.open(path, synchronous="NORMAL") as store:
        store.add_many([LabelRequest(image=im, query=vocabulary[0]) for im in images],
                       [ExpertAnswer(label=bool(i % 2)) for i in range(len(images))], "test")


def test_no_traceback_in_a_real_process(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"junk")
    proc = subprocess.run([sys.executable, "-m", "exporters.cli", str(junk)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().count("\n") == 0 and proc.stderr.startswith("Error: ")


@pytest.mark.slow
def test_bundle_members_are_flat(exported_bundle):
    _, out = exported_bundle
    with zipfile.ZipFile(out / "m.cerl") as zf:
        assert all("/" not in n and ".." not in n for n in zf.namelist())


def test_runtime_loads_the_bundle(small_bundle):
    from cerl_deploy.runtime import Runtime
    from export_fixtures import real_images

    rt = Runtime.load(small_bundle)
    assert rt.tree_matches_model
    assert rt.act(real_images(1)[0]) in rt.actions
