"""The bundle's probe set: checked at ``Runtime.load`` on the loading machine; hostile probe members."""

import io
import json
import warnings
import zipfile

import numpy as np
import pytest
from click.testing import CliRunner

from cerl_deploy.bundle import BundleError, extract_bundle, read_bundle, sha256_hex, write_bundle
from cerl_deploy.cli.run import main as run_main
from cerl_deploy.cpu import cpu_info, describe_cpu, has_int8_dot
from cerl_deploy.probe import ProbeError, ProbeSet, ProbeWarning
from cerl_deploy.runtime import Runtime
from cerl_deploy.tree import TreeSpec
from tests.helpers.trees import TREES
from tests.helpers.toy_onnx import toy_model, toy_probs, toy_weights

SIDE = 32
SPEC = TreeSpec.load(TREES / "numberline.json")
V = len(SPEC.vocabulary)


def images(n=24, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (n, SIDE, SIDE, 3), dtype=np.uint8)


def probe_bytes(n=24, weights_seed=0):
    """A probe set whose reference is the toy model with ``weights_seed``."""
    x = images(n)
    return ProbeSet(x, toy_probs(x, *toy_weights(V, weights_seed))).to_bytes()


def bundle(path, *, model_seed=0, probe=None, info=None, precision="int8"):
    """A bundle whose model is the toy model with ``model_seed`` and whose probe is ``probe``."""
    model = toy_model(SPEC.vocabulary, SIDE, seed=model_seed, task="numberline", precision=precision)
    write_bundle(path, tree_json=SPEC.canonical_json(), vocabulary=list(SPEC.vocabulary),
                 model_onnx=model.SerializeToString(), info={"precision": precision, **(info or {})},
                 probe_npz=probe_bytes() if probe is None else probe)
    return path


def test_faithful_bundle_loads_with_its_report(tmp_path):
    rt = Runtime.load(bundle(tmp_path / "ok.cerl"))
    r = rt.probe_report
    assert r is not None and r.passed and r.samples == 24 and r.pairs == 24 * V and r.agreeing == r.pairs
    assert r.max_abs_diff < 1e-5 and r.min_agreement == 0.99 and r.precision == "int8"
    assert r.cpu == describe_cpu() and r.milliseconds >= 0
    assert "agree with fp32 on 100.00%" in r.line() and ": ok (" in r.line()
    assert rt.fork().probe_report is r


def test_unfaithful_model_is_refused(tmp_path):
    # the bundled model is not the one the probe's reference came from: its decisions disagree
    path = bundle(tmp_path / "bad.cerl", model_seed=1,
                  info={"quantization": {"checked_on": {"model": "Export CPU", "machine": "x86_64",
                                                        "features": ["avx512_vnni"]}}})
    with pytest.raises(ProbeError) as err:
        Runtime.load(path)
    message = str(err.value)
    assert message.startswith(f"{path}: the int8 model is not faithful on this CPU")
    assert "below 99.00%" in message and describe_cpu() in message
    assert "checked on Export CPU (x86_64: avx512_vnni) at export" in message and "\n" not in message


def test_unfaithful_model_warn_and_off_policies(tmp_path):
    path = bundle(tmp_path / "bad.cerl", model_seed=1)
    with pytest.warns(ProbeWarning, match="not faithful on this CPU"):
        rt = Runtime.load(path, probe="warn")
    assert rt.probe_report is not None and not rt.probe_report.passed
    assert rt.act(images(1)[0]) in SPEC.actions  # it still runs
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert Runtime.load(path, probe="off").probe_report is None
    assert Runtime.load(path, probe_min_agreement=0.0).probe_report.passed
    with pytest.raises(Exception, match="unknown probe policy 'sometimes'"):
        Runtime.load(path, probe="sometimes")


def test_threshold_comes_from_the_manifest(tmp_path):
    path = bundle(tmp_path / "lenient.cerl", model_seed=1, info={"probe": {"min_agreement": 0.0}})
    assert Runtime.load(path).probe_report.min_agreement == 0.0
    bad = bundle(tmp_path / "odd.cerl", info={"probe": {"min_agreement": "high"}})
    with pytest.raises(ProbeError, match=r"info.probe.min_agreement must be a number in \[0, 1\], got 'high'"):
        Runtime.load(bad)


def test_cli_refuses_in_one_line_or_warns(tmp_path):
    path = bundle(tmp_path / "bad.cerl", model_seed=1)
    result = CliRunner().invoke(run_main, ["--bundle", str(path), "--episodes", "1"])
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1, result.output
    assert lines[0].startswith(f"Error: {path}: the int8 model is not faithful on this CPU")
    result = CliRunner().invoke(run_main, ["--bundle", str(path), "--episodes", "1", "--probe", "warn"])
    assert result.exit_code == 0, result.output
    assert f"warning: {path}: the int8 model is not faithful" in result.output
    assert "probe set: int8 decisions agree with fp32 on" in result.output and "BELOW the 99.00% threshold" in result.output


def test_bundle_without_probe_loads_unchecked(tmp_path):
    model = toy_model(SPEC.vocabulary, SIDE)
    write_bundle(tmp_path / "old.cerl", tree_json=SPEC.canonical_json(), vocabulary=list(SPEC.vocabulary),
                 model_onnx=model.SerializeToString())
    b = read_bundle(tmp_path / "old.cerl")
    assert b.probe_npz is None and "probe.npz" not in b.manifest["members"]
    assert Runtime.load(tmp_path / "old.cerl").probe_report is None


def test_probe_member_is_hashed_and_extracted(tmp_path):
    path = bundle(tmp_path / "ok.cerl")
    b = read_bundle(path)
    assert b.manifest["members"]["probe.npz"] == sha256_hex(b.probe_npz)
    written = extract_bundle(path, tmp_path / "out")
    assert sorted(written) == ["manifest.json", "model.onnx", "probe.npz", "tree.json", "vocab.json"]
    assert written["probe.npz"].read_bytes() == b.probe_npz


def _rezip(src, dst, *, drop=(), add=None):
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            if info.filename not in drop:
                zout.writestr(info, zin.read(info))
        for name, data in (add or {}).items():
            zout.writestr(name, data)
    return dst


def test_probe_member_must_match_the_manifest(tmp_path):
    good = bundle(tmp_path / "ok.cerl")
    with pytest.raises(BundleError, match="probe.npz: listed in the manifest but missing"):
        read_bundle(_rezip(good, tmp_path / "dropped.cerl", drop=("probe.npz",)))
    model = toy_model(SPEC.vocabulary, SIDE)
    write_bundle(tmp_path / "plain.cerl", tree_json=SPEC.canonical_json(), vocabulary=list(SPEC.vocabulary),
                 model_onnx=model.SerializeToString())
    with pytest.raises(BundleError, match="probe.npz: present but not listed in the manifest"):
        read_bundle(_rezip(tmp_path / "plain.cerl", tmp_path / "added.cerl", add={"probe.npz": probe_bytes()}))


def _npz(**arrays):
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _npy_with_header(shape, dtype="|u1", data=b""):
    """A .npy file whose header claims ``shape`` (the data may be shorter: a lying header)."""
    header = repr({"descr": dtype, "fortran_order": False, "shape": shape}).encode()
    header += b" " * (63 - (10 + len(header)) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header + data


x8 = images(4)
p8 = toy_probs(x8, *toy_weights(V, 0))
HOSTILE = {
    "not a zip": (b"plain bytes", "not a readable .npz"),
    "extra array": (_npz(images=x8, probs=p8, more=p8), "expected exactly the arrays"),
    "missing array": (_npz(images=x8), "expected exactly the arrays"),
    "pickled objects": (_npz(images=np.array([{"a": 1}], dtype=object), probs=p8), "'images' is object"),
    "float images": (_npz(images=x8.astype(np.float32), probs=p8), "'images' is float32"),
    "wrong image size": (_npz(images=images(4)[:, :16], probs=p8), r"expected uint8\[1..1024, 32, 32, 3\]"),
    "probs of another vocabulary": (_npz(images=x8, probs=p8[:, :1]), rf"expected float32\[4, {V}\]"),
    "probs out of range": (_npz(images=x8, probs=p8 * 3), r"'probs' must be probabilities in \[0, 1\]"),
    "NaN probs": (_npz(images=x8, probs=np.full_like(p8, np.nan)), r"'probs' must be probabilities"),
    "Fortran order": (_npz(images=np.asfortranarray(x8), probs=p8), "Fortran order"),
}


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_hostile_probe_members_are_one_line_errors(tmp_path, case):
    data, message = HOSTILE[case]
    if case == "Fortran order" and b"'fortran_order': True" not in data:
        pytest.skip("numpy wrote this array in C order")
    path = bundle(tmp_path / "x.cerl", probe=data)
    with pytest.raises(ProbeError, match=message) as err:
        Runtime.load(path)
    assert str(err.value).startswith(f"{path}: probe.npz: ") and "\n" not in str(err.value)


def test_lying_header_does_not_allocate(tmp_path):
    # a header that claims 10**12 images is refused before any data is read
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("images.npy", _npy_with_header((10**12, SIDE, SIDE, 3)))
        zf.writestr("probs.npy", _npy_with_header((4, V), "<f4"))
    with pytest.raises(ProbeError, match=r"'images' is uint8\[1000000000000, 32, 32, 3\]"):
        Runtime.load(bundle(tmp_path / "x.cerl", probe=buf.getvalue()))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("images.npy", _npy_with_header((4, SIDE, SIDE, 3), data=bytes(10)))
        zf.writestr("probs.npy", _npy_with_header((4, V), "<f4"))
    with pytest.raises(ProbeError, match="'images': truncated data"):
        Runtime.load(bundle(tmp_path / "y.cerl", probe=buf.getvalue()))


def test_cpu_info_names_the_int8_features():
    info = cpu_info()
    assert set(info) == {"model", "machine", "features"} and info["model"]
    text = describe_cpu(info)
    assert text.startswith(str(info["model"]))
    assert has_int8_dot({"machine": "x86_64", "features": ["avx2", "avx512_vnni"]})
    assert not has_int8_dot({"machine": "x86_64", "features": ["avx2"]})
    assert describe_cpu({"model": "M", "machine": "x86_64", "features": ["avx2"]}) == "M (x86_64: avx2; no VNNI)"
    assert describe_cpu({"model": "A", "machine": "aarch64", "features": ["asimddp"]}) == "A (aarch64: asimddp)"
    json.dumps(info)  # stored in metadata as JSON
