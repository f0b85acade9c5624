"""The .cerl bundle: round trip, and every way a hostile or damaged file is refused."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile

import pytest
from tests.helpers.export_fixtures import FROZENLAKE_TREE, zip_members, zip_with

from cerl_deploy import bundle as bundle_mod
from cerl_deploy.bundle import BundleError, extract_bundle, read_bundle, sha256_hex, write_bundle
from cerl_deploy.errors import CerlError
from cerl_deploy.tree import TreeSpec

SPEC = TreeSpec.load(FROZENLAKE_TREE)
MODEL = b"\x08\x09fake onnx bytes" * 100


@pytest.fixture
def good(tmp_path):
    path = tmp_path / "b.cerl"
    write_bundle(path, tree_json=SPEC.canonical_json(), vocabulary=list(SPEC.vocabulary), model_onnx=MODEL,
                 info={"precision": "fp32", "task": "frozenlake-4x4"})
    return path


def one_line_error(excinfo, *needles):
    message = str(excinfo.value)
    assert "\n" not in message
    for needle in needles:
        assert needle in message, message
    return message


def test_round_trip(good):
    b = read_bundle(good)
    assert b.tree_json == SPEC.canonical_json()
    assert b.vocabulary == list(SPEC.vocabulary)
    assert b.model_onnx == MODEL
    assert b.source == str(good)
    assert b.manifest["format"] == "cerl-bundle" and b.manifest["format_version"] == 1
    assert b.manifest["members"] == {"tree.json": sha256_hex(SPEC.canonical_json().encode()),
                                     "vocab.json": sha256_hex(zip_members(good)["vocab.json"]),
                                     "model.onnx": sha256_hex(MODEL)}
    assert b.info == {"precision": "fp32", "task": "frozenlake-4x4"}
    assert TreeSpec.from_json(b.tree_json).sha256 == SPEC.sha256
    with zipfile.ZipFile(good) as zf:
        assert zf.namelist() == ["manifest.json", "tree.json", "vocab.json", "model.onnx"]


def test_write_is_deterministic_and_leaves_no_temp_files(tmp_path, good):
    other = tmp_path / "again.cerl"
    write_bundle(other, tree_json=SPEC.canonical_json(), vocabulary=list(SPEC.vocabulary), model_onnx=MODEL,
                 info={"precision": "fp32", "task": "frozenlake-4x4"})
    assert other.read_bytes() == good.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["again.cerl", "b.cerl"]


def test_extract_writes_inside_target(good, tmp_path):
    target = tmp_path / "out" / "nested"
    written = extract_bundle(good, target)
    assert set(written) == {"manifest.json", "tree.json", "vocab.json", "model.onnx"}
    assert all(p.parent == target.resolve() for p in written.values())
    assert (target / "model.onnx").read_bytes() == MODEL
    assert json.loads((target / "vocab.json").read_text()) == list(SPEC.vocabulary)


def test_extract_writes_the_verified_bytes(good, tmp_path):
    """A bundle from another writer (compact vocab.json, no "info"): the files are its bytes."""
    members = zip_members(good)
    vocab = json.dumps(list(SPEC.vocabulary), separators=(",", ":")).encode()
    manifest = json.loads(members["manifest.json"])
    manifest["members"]["vocab.json"] = sha256_hex(vocab)
    del manifest["info"]
    members.update({"vocab.json": vocab, "manifest.json": json.dumps(manifest).encode()})
    foreign = zip_with(tmp_path / "foreign.cerl", members)
    written = extract_bundle(foreign, tmp_path / "out")
    assert {name: path.read_bytes() for name, path in written.items()} == members
    extracted = json.loads(written["manifest.json"].read_bytes())
    for name in ("tree.json", "vocab.json", "model.onnx"):
        assert sha256_hex(written[name].read_bytes()) == extracted["members"][name], name


def test_extract_replaces_a_planted_symlink_instead_of_following_it(good, tmp_path):
    target = tmp_path / "t"
    target.mkdir()
    outside = tmp_path / "outside.txt"
    outside.write_text("keep me")
    (target / "model.onnx").symlink_to(outside)
    extract_bundle(good, target)
    assert outside.read_text() == "keep me"
    assert not (target / "model.onnx").is_symlink()
    assert (target / "model.onnx").read_bytes() == MODEL


def rewritten(good, tmp_path, name="evil.cerl", **changes):
    members = zip_members(good)
    members.update(changes.pop("members", {}))
    for key in changes.pop("drop", ()):
        members.pop(key)
    return zip_with(tmp_path / name, members, changes.pop("symlinks", None))


def test_tampered_member_is_a_hash_mismatch(good, tmp_path):
    bad = rewritten(good, tmp_path, members={"model.onnx": MODEL[:-1] + b"!"})
    with pytest.raises(BundleError) as exc:
        read_bundle(bad)
    one_line_error(exc, str(bad), "model.onnx", "sha256 mismatch")


def test_tampered_manifest_hash(good, tmp_path):
    manifest = json.loads(zip_members(good)["manifest.json"])
    manifest["members"]["tree.json"] = "0" * 64
    bad = rewritten(good, tmp_path, members={"manifest.json": json.dumps(manifest).encode()})
    with pytest.raises(BundleError) as exc:
        read_bundle(bad)
    one_line_error(exc, "tree.json", "sha256 mismatch")


@pytest.mark.parametrize("name", ["../evil.txt", "a/../../evil.txt", "sub/../model.onnx"])
def test_dotdot_member_is_refused_and_nothing_escapes(good, tmp_path, name):
    bad = rewritten(good, tmp_path, members={name: b"pwned"})
    with pytest.raises(BundleError) as exc:
        read_bundle(bad)
    message = one_line_error(exc, str(bad), f"{name}: '..' in member path")
    target = tmp_path / "deep" / "target"
    target.mkdir(parents=True)
    (target / "keep.txt").write_text("keep me")
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    with pytest.raises(BundleError) as exc:
        extract_bundle(bad, target)
    assert str(exc.value) == message  # refused by the same check, before anything is written
    after = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    assert after == before  # nothing written anywhere, inside the target or next to it


@pytest.mark.parametrize("name", ["/etc/evil.txt", "/tmp/model.onnx", "C:/evil.txt"])
def test_absolute_member_is_refused(good, tmp_path, name):
    bad = rewritten(good, tmp_path, members={name: b"pwned"})
    with pytest.raises(BundleError) as exc:
        read_bundle(bad)
    one_line_error(exc, "absolute member path")


def test_backslash_member_is_refused(good, tmp_path):
    bad = rewritten(good, tmp_path, members={"..\\evil.txt": b"x"})
    with pytest.raises(BundleError) as exc:
        read_bundle(bad)
    one_line_error(exc, "backslash")


def test_symlink_entry_is_refused(good, tmp_path):
    bad = rewritten(good, tmp_path, drop=["model.onnx"], symlinks={"model.onnx": "/etc/passwd"})
    with pytest.raises(BundleError) as exc:
        read_bundle(bad)
    one_line_error(exc, "model.onnx", "symlink")


def test_unknown_member(good, tmp_path):
    bad = rewritten(good, tmp_path, members={"extra.py": b"print(1)"})
    with pytest.raises(BundleError) as exc:
        read_bundle(bad)
    one_line_error(exc, "extra.py", "unknown member")


@pytest.mark.parametrize("member", ["manifest.json", "tree.json", "vocab.json", "model.onnx"])
def test_missing_member(good, tmp_path, member):
    bad = rewritten(good, tmp_path, drop=[member])
    with pytest.raises(BundleError) as exc:
        read_bundle(bad)
    one_line_error(exc, member, "missing member")


def test_duplicate_member(good, tmp_path):
    members = zip_members(good)
    path = tmp_path / "dup.cerl"
    with zipfile.ZipFile(path, "w") as zf:
        for name, data in members.items():
            zf.writestr(name, data)
        with pytest.warns(UserWarning):
            zf.writestr("model.onnx", b"other")
    with pytest.raises(BundleError) as exc:
        read_bundle(path)
    one_line_error(exc, "model.onnx", "twice")


def test_zip_bomb_is_capped(good, tmp_path, monkeypatch):
    monkeypatch.setitem(bundle_mod.MAX_MEMBER_BYTES, "model.onnx", 1 << 16)
    bomb = b"\0" * (1 << 20)  # compresses to about 1 KiB
    manifest = json.loads(zip_members(good)["manifest.json"])
    manifest["members"]["model.onnx"] = sha256_hex(bomb)
    bad = rewritten(good, tmp_path, members={"model.onnx": bomb, "manifest.json": json.dumps(manifest).encode()})
    assert bad.stat().st_size < 20_000
    with pytest.raises(BundleError) as exc:
        read_bundle(bad)
    one_line_error(exc, "model.onnx", "exceeds the cap")


def test_lying_size_header_is_still_capped(good, tmp_path, monkeypatch):
    """A header that under-reports the size is caught while reading (CRC/size) or by the cap."""
    monkeypatch.setitem(bundle_mod.MAX_MEMBER_BYTES, "model.onnx", 1 << 16)
    bomb = b"\0" * (1 << 20)
    bad = rewritten(good, tmp_path, members={"model.onnx": bomb})
    raw = bytearray(bad.read_bytes())
    # Patch the central-directory and local uncompressed sizes of model.onnx down to 100 bytes.
    with zipfile.ZipFile(bad) as zf:
        info = zf.getinfo("model.onnx")
    size = (1 << 20).to_bytes(4, "little")
    count = 0
    start = 0
    while (i := raw.find(size, start)) >= 0:
        raw[i:i + 4] = (100).to_bytes(4, "little")
        start = i + 4
        count += 1
    assert count >= 2 and info.file_size == 1 << 20
    bad.write_bytes(bytes(raw))
    with pytest.raises(BundleError) as exc:
        read_bundle(bad)
    one_line_error(exc, "model.onnx")


def test_not_a_zip_and_missing_file(tmp_path):
    junk = tmp_path / "junk.cerl"
    junk.write_bytes(b"not a zip at all")
    with pytest.raises(BundleError) as exc:
        read_bundle(junk)
    one_line_error(exc, str(junk), "not a zip")
    with pytest.raises(BundleError) as exc:
        read_bundle(tmp_path / "nope.cerl")
    one_line_error(exc, "no such file")


@pytest.mark.parametrize("manifest, needle", [
    (b"{not json", "not valid UTF-8 JSON"),
    (json.dumps({"format": "other"}).encode(), "not a cerl bundle manifest"),
    (json.dumps({"format": "cerl-bundle", "format_version": 2, "members": {}}).encode(), "format version 2"),
    (json.dumps({"format": "cerl-bundle", "format_version": 1, "members": []}).encode(), "members"),
])
def test_bad_manifest(good, tmp_path, manifest, needle):
    bad = rewritten(good, tmp_path, members={"manifest.json": manifest})
    with pytest.raises(BundleError) as exc:
        read_bundle(bad)
    one_line_error(exc, "manifest.json", needle)


def test_bad_vocab_json_with_matching_hash(good, tmp_path):
    vocab = json.dumps({"not": "a list"}).encode()
    manifest = json.loads(zip_members(good)["manifest.json"])
    manifest["members"]["vocab.json"] = sha256_hex(vocab)
    bad = rewritten(good, tmp_path, members={"vocab.json": vocab, "manifest.json": json.dumps(manifest).encode()})
    with pytest.raises(BundleError) as exc:
        read_bundle(bad)
    one_line_error(exc, "vocab.json", "list of query strings")


@pytest.mark.parametrize("kwargs, needle", [
    (dict(tree_json="{broken"), "tree.json"),
    (dict(vocabulary=[]), "vocabulary"),
    (dict(vocabulary=["a", "a"]), "twice"),
    (dict(model_onnx=b""), "model.onnx"),
    (dict(info={"x": object()}), "info"),
])
def test_write_rejects_bad_inputs(tmp_path, kwargs, needle):
    args = dict(tree_json=SPEC.canonical_json(), vocabulary=list(SPEC.vocabulary), model_onnx=MODEL, info={})
    args.update(kwargs)
    with pytest.raises(BundleError) as exc:
        write_bundle(tmp_path / "x.cerl", **args)
    one_line_error(exc, needle)
    assert not list(tmp_path.iterdir())


def test_bundle_error_is_a_cerl_error():
    assert issubclass(BundleError, CerlError)


def test_bundle_module_is_torch_free_and_pickle_free():
    source = bundle_mod.__file__
    text = open(source, encoding="utf-8").read()
    assert "pickle" not in text.replace("No pickle", "").replace("no pickle", "")
    script = (
        "import sys\n"
        "class B:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in ('torch', 'onnx', 'onnxscript'):\n"
        "            raise ImportError('blocked ' + name)\n"
        "sys.meta_path.insert(0, B())\n"
        "import cerl_deploy.bundle\n"
        "assert not any(m.split('.')[0] in ('torch', 'onnx') for m in sys.modules)\n"
        "print('ok')\n"
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "ok" in proc.stdout


@pytest.mark.parametrize("member", ["manifest.json", "tree.json", "vocab.json"])
def test_deeply_nested_json_member(good, tmp_path, member):
    deep = b"[" * 100_000  # json.loads raises RecursionError on this, not JSONDecodeError
    members = {member: deep}
    if member != "manifest.json":
        manifest = json.loads(zip_members(good)["manifest.json"])
        manifest["members"][member] = sha256_hex(deep)
        members["manifest.json"] = json.dumps(manifest).encode()
    bad = rewritten(good, tmp_path, members=members)
    with pytest.raises(BundleError) as exc:
        read_bundle(bad)
    assert str(exc.value).startswith(f"{bad}: {member}: not valid UTF-8 JSON (nested too deeply to parse")


BIG_INT = "9" * 5000  # past Python's 4,300-digit int-string limit


def with_member(good, tmp_path, member, data: bytes):
    """``good`` with ``member`` replaced by ``data`` and the manifest's hash updated to match."""
    manifest = json.loads(zip_members(good)["manifest.json"])
    manifest["members"][member] = sha256_hex(data)
    return rewritten(good, tmp_path, members={member: data, "manifest.json": json.dumps(manifest).encode()})


@pytest.mark.parametrize("query", ["\\ud800", "two\\nlines", "\\u001b]0;owned\\u0007", "\\u202e"])
def test_a_hostile_query_in_the_vocabulary_is_refused_with_its_index(good, tmp_path, query):
    vocab = json.dumps(list(SPEC.vocabulary)).replace('"]', f'", "{query}"]').encode()
    bad = with_member(good, tmp_path, "vocab.json", vocab)
    with pytest.raises(BundleError) as exc:
        read_bundle(bad)
    one_line_error(exc, f"{bad}: vocab.json: $[{len(SPEC.vocabulary)}]: the query holds")
    with pytest.raises(BundleError):
        write_bundle(tmp_path / "w.cerl", tree_json=SPEC.canonical_json(), model_onnx=MODEL,
                     vocabulary=[*SPEC.vocabulary, json.loads(f'"{query}"')])


@pytest.mark.parametrize("member, data", [
    ("vocab.json", f'["a", {BIG_INT}]'.encode()),
    ("vocab.json", b'["a", NaN]'),
    ("tree.json", f'{{"type": "action", "name": "A", "function": "GO", "x": {BIG_INT}}}'.encode()),
])
def test_hostile_json_numbers_in_members_are_one_line(good, tmp_path, member, data):
    bad = with_member(good, tmp_path, member, data)
    with pytest.raises(BundleError) as exc:
        read_bundle(bad)
    one_line_error(exc, f"{bad}: {member}: not valid UTF-8 JSON")


@pytest.mark.parametrize("change", [
    lambda m: m.__setitem__("format_version", "BIG"),
    lambda m: m["info"].__setitem__("task", "frozen\nlake"),
    lambda m: m["info"].__setitem__("a\u001bkey", 1),
    lambda m: m["info"].__setitem__("list", ["ok", "\ud800"]),
])
def test_hostile_manifests_are_one_line(good, tmp_path, change):
    manifest = json.loads(zip_members(good)["manifest.json"])
    change(manifest)
    raw = json.dumps(manifest).replace('"BIG"', BIG_INT).encode()
    bad = rewritten(good, tmp_path, members={"manifest.json": raw})
    with pytest.raises(BundleError) as exc:
        read_bundle(bad)
    one_line_error(exc, f"{bad}: manifest.json: ")


def test_a_vocabulary_past_the_cap_is_refused(good, tmp_path):
    vocab = json.dumps([f"q{i}" for i in range(bundle_mod.MAX_VOCABULARY + 1)]).encode()
    bad = with_member(good, tmp_path, "vocab.json", vocab)
    with pytest.raises(BundleError) as exc:
        read_bundle(bad)
    one_line_error(exc, "queries; at most 65,536")


@pytest.mark.parametrize("name", ["\x01anifest.json", "model.onnx\n", "vocab\x1b[2J.json"])
def test_a_member_name_with_control_characters_is_refused_escaped(good, tmp_path, name):
    members = zip_members(good)
    members[name] = members.pop(name.replace("\x01", "m").replace("\n", "").replace("\x1b[2J", ""))
    bad = rewritten(good, tmp_path, members=members)
    with pytest.raises(BundleError) as exc:
        read_bundle(bad)
    message = one_line_error(exc, "control characters in member name")
    assert message.isprintable()
