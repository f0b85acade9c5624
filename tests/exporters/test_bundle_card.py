"""The bundle's optional card.json: hashed like the other members, a plain JSON object, refused in one line otherwise."""

from __future__ import annotations

import json
import zipfile

import pytest
from tests.helpers.export_fixtures import FROZENLAKE_TREE, zip_members, zip_with

from cerl_deploy.bundle import MAX_CARD_DEPTH, MAX_MEMBER_BYTES, BundleError, extract_bundle, read_bundle, sha256_hex, write_bundle
from cerl_deploy.tree import TreeSpec

SPEC = TreeSpec.load(FROZENLAKE_TREE)
MODEL = b"\x08\x09fake onnx bytes" * 100
CARD = {"card_version": 1, "task": "frozenlake-4x4", "evaluation": {"episodes": 100, "success_rate": 0.97},
        "license": "MIT"}


def write(path, **extra):
    write_bundle(path, tree_json=SPEC.canonical_json(), vocabulary=list(SPEC.vocabulary), model_onnx=MODEL,
                 info={"precision": "fp32"}, **extra)
    return path


def test_card_round_trip_is_hashed_in_the_manifest(tmp_path):
    path = write(tmp_path / "b.cerl", card=CARD)
    b = read_bundle(path)
    assert b.card == CARD
    members = zip_members(path)
    assert b.manifest["members"]["card.json"] == sha256_hex(members["card.json"])
    assert json.loads(members["card.json"]) == CARD
    assert sorted(extract_bundle(path, tmp_path / "x")) == ["card.json", "manifest.json", "model.onnx", "tree.json", "vocab.json"]


def test_a_bundle_without_a_card_still_loads(tmp_path):
    b = read_bundle(write(tmp_path / "b.cerl"))
    assert b.card is None and "card.json" not in b.manifest["members"]
    with zipfile.ZipFile(tmp_path / "b.cerl") as zf:
        assert "card.json" not in zf.namelist()


def with_card(tmp_path, raw: bytes, listed: bool = True):
    """A copy of a card-less bundle with ``raw`` as card.json (its hash in the manifest when ``listed``)."""
    members = zip_members(write(tmp_path / "plain.cerl"))
    manifest = json.loads(members["manifest.json"])
    if listed:
        manifest["members"]["card.json"] = sha256_hex(raw)
    members.update({"manifest.json": json.dumps(manifest).encode(), "card.json": raw})
    return zip_with(tmp_path / "evil.cerl", members)


def nested(depth: int):
    card = {"x": 1}
    for _ in range(depth - 1):
        card = {"x": card}
    return card


@pytest.mark.parametrize("raw, needle", [
    (b"[1, 2]", "a model card must be a JSON object, got a list"),
    (b'"text"', "a model card must be a JSON object, got a string"),
    (b"{not json", "not valid UTF-8 JSON"),
    (b"\xff\xfe{}", "not valid UTF-8 JSON"),
    (json.dumps(nested(MAX_CARD_DEPTH + 1)).encode(), f"nested deeper than {MAX_CARD_DEPTH} levels"),
    (b"[" * 100_000, "nested too deeply to parse"),
    (b'{"a": NaN}', "NaN is not JSON"),
    (json.dumps({"a\nb": [nested(MAX_CARD_DEPTH)]}).encode(), "nested deeper than"),
])
def test_hostile_cards_are_one_line_errors(tmp_path, raw, needle):
    bad = with_card(tmp_path, raw)
    with pytest.raises(BundleError) as exc:
        read_bundle(bad)
    message = str(exc.value)
    assert "\n" not in message and message.startswith(f"{bad}: card.json: ") and needle in message, message


def test_a_card_at_the_depth_limit_loads(tmp_path):
    assert read_bundle(with_card(tmp_path, json.dumps(nested(MAX_CARD_DEPTH)).encode())).card == nested(MAX_CARD_DEPTH)


def test_a_huge_card_is_refused_before_it_is_read(tmp_path):
    raw = json.dumps({"pad": "x" * MAX_MEMBER_BYTES["card.json"]}).encode()
    with pytest.raises(BundleError) as exc:
        read_bundle(with_card(tmp_path, raw))
    assert "card.json" in str(exc.value) and "exceeds the cap" in str(exc.value) and "\n" not in str(exc.value)
    with pytest.raises(BundleError, match="card.json: .* exceeds the cap"):
        write(tmp_path / "big.cerl", card={"pad": "x" * MAX_MEMBER_BYTES["card.json"]})


def test_an_unlisted_or_tampered_card_is_refused(tmp_path):
    with pytest.raises(BundleError, match="card.json: present but not listed in the manifest"):
        read_bundle(with_card(tmp_path, b"{}", listed=False))
    members = zip_members(write(tmp_path / "b.cerl", card=CARD))
    members["card.json"] = json.dumps({**CARD, "evaluation": {"success_rate": 1.0}}).encode()
    with pytest.raises(BundleError, match="card.json: sha256 mismatch"):
        read_bundle(zip_with(tmp_path / "t.cerl", members))


@pytest.mark.parametrize("card, needle", [
    ([1], "must be a JSON object"),
    ({"a": float("inf")}, "$.a: inf is not plain JSON"),
    ({"a": {1: 2}}, "$.a: object keys must be strings"),
    ({"a": (1, 2), "b": {"c": object()}}, "$.b.c: a value of type object is not plain JSON data"),
    (nested(MAX_CARD_DEPTH + 1), "nested deeper than"),
])
def test_writing_refuses_what_reading_would(tmp_path, card, needle):
    with pytest.raises(BundleError) as exc:
        write(tmp_path / "b.cerl", card=card)
    assert needle in str(exc.value) and not (tmp_path / "b.cerl").exists()
