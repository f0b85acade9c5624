"""``cerl-export``: the happy path, and bad inputs as one line with exit code 2 (no traceback)."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile

import pytest
import torch
from click.testing import CliRunner
from tests.helpers.export_fixtures import checkpoint_file, shared_export, zip_members, zip_with  # noqa: F401  (fixture)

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
    assert_one_line_error(run("--verify-bundle", bad), f"{bad}:model.onnx: not a loadable ONNX model")


def test_verify_bundle_refuses_what_the_runtime_refuses(small_bundle, tmp_path):
    """Hashes and vocab.json agree with the model here, but the tree asks a query the model lacks."""
    b = read_bundle(small_bundle)
    tree = json.loads(b.tree_json)
    tree["children"][0]["children"][0]["function"] = "Is it raining?"
    bad = tmp_path / "unanswerable.cerl"
    write_bundle(bad, tree_json=json.dumps(tree), vocabulary=b.vocabulary, model_onnx=b.model_onnx)
    assert_one_line_error(run("--verify-bundle", bad), "lacks 1 of the", "'Is it raining?'")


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
    from tests.helpers.export_fixtures import real_images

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
    from cerl_deploy.experts.base import ExpertAnswer, LabelRequest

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
    from tests.helpers.export_fixtures import real_images

    rt = Runtime.load(small_bundle)
    assert rt.tree_matches_model
    assert rt.act(real_images(1)[0]) in rt.actions


# --- checked before anything is written ----------------------------------------------------------
def _with_vocabulary(checkpoint_file, path, change):
    payload = torch.load(checkpoint_file, weights_only=True)
    payload["vocabulary"] = change(list(payload["vocabulary"]))
    torch.save(payload, path)


@pytest.mark.parametrize("change, needle", [
    (lambda v: v[:-1] + ["Is it raining?"], "the vocabulary lacks 1 of the {n_all} queries of the checkpoint's tree: "
                                            "'{last}'"),
    (lambda v: v[:-1] + [v[0]], "the vocabulary lists the query '{first}' twice"),
    (lambda v: v[:-1] + [7], "the vocabulary must be a non-empty list of query strings"),
    (lambda v: v[:-1] + [""], "the vocabulary must be a non-empty list of query strings"),
])
def test_a_vocabulary_the_runtime_would_refuse_is_refused_up_front(checkpoint_file, tmp_path, change, needle):  # noqa: F811
    from training.checkpoint import Checkpoint

    original = list(Checkpoint.load(checkpoint_file).vocabulary)
    ckpt = tmp_path / "model.pt"
    _with_vocabulary(checkpoint_file, ckpt, change)
    result = run(ckpt, "--bundle", tmp_path / "m.cerl", "--json", tmp_path / "r.json", "--parity-samples", 4)
    assert_one_line_error(result, f"Error: {ckpt}: " + needle.format(
        last=original[-1], first=original[0], n=len(original) - 1, n_all=len(original)))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.pt"]  # nothing written, no temp file


@pytest.mark.parametrize("args, needle", [
    (["-o", "x.onnx", "--bundle", "x.onnx"], "x.onnx: given as both -o/--out and --bundle"),
    (["-o", "m.onnx", "--json", "m.onnx"], "m.onnx: given as both -o/--out and --json"),
    (["--bundle", "r.json", "--json", "r.json"], "r.json: given as both --bundle and --json"),
    (["-o", "m.onnx", "--quantize", "int8", "--bundle", "m.int8.onnx"],
     "m.int8.onnx: given as both the int8 model and --bundle"),
    (["-o", "m.onnx", "--bundle", "sub/../m.onnx"], "given as both -o/--out and --bundle"),
])
def test_output_paths_must_be_distinct(checkpoint_file, tmp_path, monkeypatch, args, needle):  # noqa: F811
    ckpt = tmp_path / "model.pt"
    ckpt.write_bytes(checkpoint_file.read_bytes())
    (tmp_path / "sub").mkdir()
    for name in ("x.onnx", "m.onnx", "r.json"):
        (tmp_path / name).write_text("keep me")
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()}
    monkeypatch.chdir(tmp_path)
    assert_one_line_error(run(ckpt, *args, "--parity-samples", 4), needle)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()} == before


def test_the_final_gates_are_the_runtimes_own(small_bundle, tmp_path):
    """What cerl-export moves into place must load in cerl_deploy, with the checkpoint's tree."""
    from cerl_deploy.tree import TreeSpec
    from exporters.cli import _runtime_accepts_bundle, _runtime_accepts_model
    from exporters.onnx_export import ExportError

    b = read_bundle(small_bundle)
    model = tmp_path / "m.onnx"
    model.write_bytes(b.model_onnx)
    _runtime_accepts_model(model, TreeSpec.from_json(b.tree_json), shown=tmp_path / "final.onnx")
    other = TreeSpec.from_dict({"type": "sequence", "name": "s", "children": [
        {"type": "condition", "name": "c", "function": "Is it raining?"},
        {"type": "action", "name": "a", "function": "LEFT"}]})
    with pytest.raises(ExportError) as exc:
        _runtime_accepts_model(model, other, shown=tmp_path / "final.onnx")
    assert str(exc.value).startswith(f"{tmp_path / 'final.onnx'}: the model's vocabulary lacks 1 of the 1 queries")
    assert str(exc.value).endswith("(the runtime refuses it; not written)") and "\n" not in str(exc.value)

    _runtime_accepts_bundle(small_bundle, shown=small_bundle)
    bad = tmp_path / "bad.cerl"
    write_bundle(bad, tree_json=other.canonical_json(), vocabulary=b.vocabulary, model_onnx=b.model_onnx)
    with pytest.raises(ExportError) as exc:
        _runtime_accepts_bundle(bad, shown=tmp_path / "final.cerl")
    assert str(exc.value).startswith(f"{tmp_path / 'final.cerl'}: the runtime refuses the bundle, not written: ")
    assert "'Is it raining?'" in str(exc.value)


# --- an install without the [train] extra ---------------------------------------------------------
WITHOUT_TRAIN_EXTRA = """
import sys

class NotInstalled:
    # what Python raises for a package that is not installed at all
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("torch", "onnx", "onnxscript"):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)

sys.meta_path.insert(0, NotInstalled())
from exporters.cli import main
sys.argv = ["cerl-export", *sys.argv[1:]]
try:
    main()
finally:
    assert not any(m.split(".")[0] in ("torch", "onnx") for m in sys.modules), "torch or onnx got imported"
"""


def test_export_without_the_train_extra_is_one_line(checkpoint_file):  # noqa: F811
    proc = subprocess.run([sys.executable, "-c", WITHOUT_TRAIN_EXTRA, str(checkpoint_file)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip() == ("Error: cerl-export needs torch and onnx (onnx is not installed): "
                                   "pip install 'cerl-deploy[train]'")


def test_verify_bundle_needs_neither_torch_nor_onnx(small_bundle):
    proc = subprocess.run([sys.executable, "-c", WITHOUT_TRAIN_EXTRA, "--verify-bundle", str(small_bundle)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert f"{small_bundle}: valid cerl bundle" in proc.stdout


def test_rollout_observations_close_their_env(track_envs):
    import exporters.observations as observations
    from cerl_deploy.errors import CerlError

    made = track_envs(observations)
    assert len(observations.rollout_observations("frozenlake-4x4", 16, ["q"], 3)) == 3
    with pytest.raises(CerlError, match="seeds must stay below"):  # and when it fails part-way
        observations.rollout_observations("frozenlake-4x4", 16, ["q"], 200, seed_base=999_999)
    assert [env.closed for env in made] == [True, True]


@pytest.mark.parametrize("option", ["-o", "--bundle", "--json"])
def test_output_paths_are_checked_before_any_work(checkpoint_file, tmp_path, option):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    line = assert_one_line_error(run(checkpoint_file, option, a_file / "out.x"), option, "is a file, not a folder")
    assert ".tmp" not in line  # names the path given, never a temporary file
    assert_one_line_error(run(checkpoint_file, option, tmp_path), str(tmp_path))


def test_usage_errors_are_one_line(checkpoint_file, tmp_path):
    assert_one_line_error(run(checkpoint_file, "--parity-samples", "-1"), "--parity-samples")
    assert_one_line_error(run(checkpoint_file, "--quantize", "int4"), "--quantize")


@pytest.mark.parametrize("name", ["\\ud800", "Go\\u001b[2K\\rFAKE", "two\\nlines"])
def test_a_bundle_whose_tree_holds_a_hostile_name_is_refused_everywhere(tmp_path_factory, tmp_path, name):
    from cerl_deploy.cli.run import main as run_main

    ck, onnx_path = shared_export(tmp_path_factory)
    tree = ck.tree.canonical_json().replace('"name":"', f'"name":"{name}', 1)
    assert name in tree
    path = tmp_path / "hostile.cerl"
    write_bundle(path, tree_json=tree, vocabulary=list(ck.vocabulary), model_onnx=onnx_path.read_bytes())
    assert_one_line_error(run("--verify-bundle", path), "tree: $.", ".name: 'name' holds")
    result = CliRunner().invoke(run_main, ["--bundle", str(path), "--episodes", "1"])
    assert_one_line_error(result, "tree: $.", ".name: 'name' holds")
