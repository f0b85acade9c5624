"""Property-based fuzzing (hypothesis) of the parsers that read files from elsewhere: tree JSON,
``.cerl`` bundles and their manifests, and the strict JSON reader under them. Whatever the input,
the only failure is the module's own one-line error; whatever is accepted round-trips.

Bounded: a fixed number of examples per property, no example database on disk, a few seconds in all.
"""

import io
import json
import zipfile

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cerl_deploy import safe_json
from cerl_deploy.bundle import MANIFEST, BundleError, _read_manifest, read_bundle, sha256_hex, write_bundle
from cerl_deploy.errors import TreeError
from cerl_deploy.tree import NODE_TYPES, TreeSpec

FUZZ = settings(max_examples=120, deadline=None, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

# text that includes what hostile files hold: controls, surrogates, separators, escapes
HOSTILE_CHARS = st.sampled_from(["\x00", "\n", "\r", "\x1b", "\x9b", "\u2028", "\u202e", "\ud800", "\udfff",
                                 "\ufeff", '"', "\\", "{", "["])
TEXT = st.text(st.one_of(st.characters(), HOSTILE_CHARS), max_size=12)
SCALARS = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=False,
                    allow_infinity=False), TEXT)
JSON_VALUES = st.recursive(SCALARS, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                             st.dictionaries(TEXT, inner, max_size=4)), max_leaves=20)


def _node(children):
    kinds = st.sampled_from([*NODE_TYPES, "Selector", "", "loop"])
    base = st.fixed_dictionaries({"type": kinds, "name": st.one_of(TEXT, st.just("N"), SCALARS)},
                                 optional={"function": st.one_of(TEXT, st.just("Is it?"), SCALARS),
                                           "children": st.lists(children, max_size=3),
                                           "child": children, "policy": st.one_of(TEXT, st.just("success_on_one")),
                                           "extra": SCALARS})
    return base


TREE_LIKE = st.recursive(st.fixed_dictionaries({"type": st.sampled_from(["action", "condition"]),
                                                "name": st.one_of(TEXT, st.just("Leaf")),
                                                "function": st.one_of(TEXT, st.just("GO"))}),
                         _node, max_leaves=12)


def _assert_one_line(exc: BaseException) -> None:
    text = str(exc)
    assert "\n" not in text and "\r" not in text and text.isprintable(), repr(text)
    text.encode("utf-8")  # no lone surrogate reaches an error line


def _check_tree_text(text: str) -> None:
    try:
        spec = TreeSpec.from_json(text, "fuzz.json")
    except TreeError as exc:
        _assert_one_line(exc)
        return
    # accepted: printable, serialisable, and stable under a round trip
    again = TreeSpec.from_json(spec.canonical_json(), "again.json")
    assert again.sha256 == spec.sha256 and again.vocabulary == spec.vocabulary
    for node in spec.nodes:
        assert safe_json.text_problem(node.name) is None
        node.name.encode("utf-8")


@FUZZ
@given(TREE_LIKE)
def test_tree_like_json_is_parsed_or_refused_in_one_line(data):
    _check_tree_text(json.dumps(data, ensure_ascii=False) if _encodable(data) else json.dumps(data))


@FUZZ
@given(st.one_of(TEXT, JSON_VALUES.map(json.dumps), st.text(st.sampled_from('{}[]":,0123456789eE.-+ \nNaInfty'),
                                                              max_size=60)))
def test_any_text_is_a_tree_or_a_tree_error(text):
    _check_tree_text(text)


@FUZZ
@given(st.text(st.sampled_from('{}[]":,0123456789eE.-+ \ntruefalsenulNaInfy\\u'), max_size=80))
def test_safe_json_raises_only_json_errors_and_agrees_with_json(text):
    try:
        value = safe_json.loads(text)
    except json.JSONDecodeError:
        return
    assert value == json.loads(text)  # what it accepts, it reads as json does
    json.dumps(value, allow_nan=False)  # and it is JSON (no NaN, no inf)


@pytest.fixture(scope="module")
def good_bundle(tmp_path_factory):
    spec = TreeSpec.from_json('{"type": "selector", "name": "R", "children": ['
                              '{"type": "sequence", "name": "S", "children": ['
                              '{"type": "condition", "name": "C", "function": "Is it?"},'
                              '{"type": "action", "name": "A", "function": "GO"}]},'
                              '{"type": "action", "name": "B", "function": "STOP"}]}')
    path = tmp_path_factory.mktemp("fuzz") / "good.cerl"
    write_bundle(path, tree_json=spec.canonical_json(), vocabulary=list(spec.vocabulary), model_onnx=b"m" * 64,
                 info={"task": "t"})
    return path


@FUZZ
@given(st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), min_size=1, max_size=4),
       st.one_of(st.none(), st.integers(0, 10**6)))
def test_damaged_bundle_bytes_are_one_line_bundle_errors(good_bundle, tmp_path_factory, flips, cut):
    data = bytearray(good_bundle.read_bytes())
    for position, value in flips:
        data[position % len(data)] = value
    if cut is not None:
        data = data[: cut % len(data)]
    path = tmp_path_factory.mktemp("bad") / "b.cerl"
    path.write_bytes(bytes(data))
    try:
        bundle = read_bundle(path)
    except BundleError as exc:
        _assert_one_line(exc)
        return
    original = read_bundle(good_bundle)  # a flip in slack bytes: then the contents are the same
    assert (bundle.tree_json, bundle.vocabulary, bundle.model_onnx) == (original.tree_json, original.vocabulary,
                                                                       original.model_onnx)


@FUZZ
@given(JSON_VALUES, st.dictionaries(st.sampled_from(["format", "format_version", "members", "info"]), JSON_VALUES))
def test_manifests_are_checked_or_refused_in_one_line(value, fields):
    base = {"format": "cerl-bundle", "format_version": 1,
            "members": {n: "0" * 64 for n in ("tree.json", "vocab.json", "model.onnx")}, "info": {}}
    for candidate in (value, {**base, **fields}):
        raw = json.dumps(candidate).encode()
        try:
            manifest = _read_manifest(raw, "fuzz.cerl")
        except BundleError as exc:
            _assert_one_line(exc)
            continue
        assert manifest["format"] == "cerl-bundle" and manifest["format_version"] == 1
        assert set(manifest["members"]) == {"tree.json", "vocab.json", "model.onnx"}


@FUZZ
@given(st.lists(st.one_of(TEXT, SCALARS), max_size=5))
def test_bundle_vocabularies_are_checked_in_one_line(good_bundle, tmp_path_factory, vocabulary):
    with zipfile.ZipFile(good_bundle) as zf:
        members = {i.filename: zf.read(i) for i in zf.infolist()}
    raw = json.dumps(vocabulary).encode()
    manifest = json.loads(members[MANIFEST])
    manifest["members"]["vocab.json"] = sha256_hex(raw)
    members.update({"vocab.json": raw, MANIFEST: json.dumps(manifest).encode()})
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    path = tmp_path_factory.mktemp("vocab") / "v.cerl"
    path.write_bytes(buffer.getvalue())
    try:
        bundle = read_bundle(path)
    except BundleError as exc:
        _assert_one_line(exc)
        return
    assert bundle.vocabulary == vocabulary and all(safe_json.text_problem(q) is None for q in vocabulary)


def _encodable(value) -> bool:
    try:
        json.dumps(value, ensure_ascii=False).encode("utf-8")
        return True
    except UnicodeEncodeError:
        return False
