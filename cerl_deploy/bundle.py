"""The ``.cerl`` bundle: one zip file holding everything the runtime needs to run a tree.

Members (these, flat, nothing else; ``probe.npz``, ``card.json`` and ``env.json`` are optional)::

    manifest.json   {"format": "cerl-bundle", "format_version": 1,
                     "members": {"tree.json": sha256, "vocab.json": sha256, "model.onnx": sha256,
                                 "probe.npz": sha256, "card.json": sha256},  # these two when present
                     "info": {...}}                      # plain provenance data (precision, task, ...)
    tree.json       the behavior tree (canonical JSON text)
    vocab.json      the model's query vocabulary: a JSON list of strings, position = column of probs
    model.onnx      the self-contained ONNX classifier (see :mod:`cerl_deploy.condition_model`)
    probe.npz       a few dozen images and the fp32 model's p(true) on them, checked at load time
                    on the deployment machine (see :mod:`cerl_deploy.probe`)
    card.json       the model card: one JSON object of plain data, at most 256 KiB and nested at most
                    8 deep (see :mod:`cerl_deploy.model_card`, which renders it as Markdown)
    env.json        an own env's options, recorded at training time (entry point or gymnasium id,
                    env kwargs, obs key, image source, action map, success key, oracle, max steps):
                    plain data that nothing here acts on. ``cerl-run --bundle`` plays that env when
                    no ``--env`` is given (:func:`cerl_deploy.tasks.env_spec.recorded_spec` says when
                    a recorded entry point is used)

:func:`read_bundle` trusts nothing in the file: it refuses absolute paths, ``..`` (or ``.``,
backslash, empty) path components, symlink and directory entries, encrypted entries, duplicate,
unknown or missing members, members larger than a fixed cap (a zip bomb is read in bounded pieces,
so a lying header cannot make it allocate more), damaged data and any member whose sha256 differs
from the manifest. Every refusal is one :class:`BundleError` line naming the file and the member.
:func:`extract_bundle` verifies first, then writes members only inside the target folder.

Only the standard library (zipfile, json, hashlib); no pickle anywhere; no torch, no onnx.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import os
import stat
import tempfile
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cerl_deploy import safe_json
from cerl_deploy.errors import CerlError

FORMAT = "cerl-bundle"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
TREE = "tree.json"
VOCAB = "vocab.json"
MODEL = "model.onnx"
PROBE = "probe.npz"
CARD = "card.json"
ENV = "env.json"
MEMBERS = (TREE, VOCAB, MODEL)
"""The payload members every bundle has, each listed with its sha256 in the manifest."""
OPTIONAL_MEMBERS = (PROBE, CARD, ENV)
"""Payload members a bundle may have (listed in the manifest when present): see :mod:`cerl_deploy.probe`
and :mod:`cerl_deploy.model_card`."""

MiB = 1 << 20
MAX_MEMBER_BYTES = {MANIFEST: 1 * MiB, TREE: 16 * MiB, VOCAB: 16 * MiB, MODEL: 1024 * MiB, PROBE: 64 * MiB,
                    CARD: 256 * 1024, ENV: 64 * 1024}
"""Uncompressed size caps per member (the Table 3 network is about 26 MiB in fp32)."""
MAX_VOCABULARY = 65_536
"""Queries of a vocabulary at most (a tree has tens; the model's output has one column per query)."""
MAX_CARD_DEPTH = 8
"""Deepest nesting of objects and lists in ``card.json`` (a card is a few levels deep)."""
MAX_ENTRIES = 64
"""More entries than this is not a bundle (and not worth listing one by one)."""

_ZIP_TIME = (1980, 1, 1, 0, 0, 0)  # fixed timestamps: the same inputs give the same bytes
_CHUNK = 1 * MiB


class BundleError(CerlError):
    """A ``.cerl`` file that is not a valid, untampered bundle (or inputs that cannot make one)."""


@dataclass(frozen=True, eq=False)
class Bundle:
    """A verified bundle's contents."""

    tree_json: str
    vocabulary: list[str]
    model_onnx: bytes = field(repr=False)
    manifest: dict[str, Any]
    source: str
    probe_npz: bytes | None = field(default=None, repr=False)
    card: dict[str, Any] | None = None
    """The model card (``card.json``), when the bundle has one."""
    env: dict[str, Any] | None = None
    """The own env's recorded options (``env.json``), when the bundle has them."""

    @property
    def info(self) -> dict[str, Any]:
        return dict(self.manifest.get("info", {}))


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


# --- writing -----------------------------------------------------------------------------------
def write_bundle(path: str | Path, *, tree_json: str, vocabulary: list[str], model_onnx: bytes,
                 info: dict | None = None, probe_npz: bytes | None = None, card: dict | None = None,
                 env: dict | None = None) -> None:
    """Write a bundle atomically (a temp file in the same folder, then ``os.replace``).

    ``probe_npz``: the optional probe set (:meth:`cerl_deploy.probe.ProbeSet.to_bytes`);
    ``card``: the optional model card, a dict of plain JSON data (:mod:`cerl_deploy.model_card`);
    ``env``: an own env's options (:class:`cerl_deploy.tasks.env_spec.EnvSpec` as a dict), plain data.
    """
    path = Path(path)
    source = str(path)
    if not isinstance(tree_json, str):
        raise BundleError(f"{source}: {TREE}: the tree must be JSON text (str), got {type(tree_json).__name__}")
    try:
        safe_json.loads(tree_json)
    except json.JSONDecodeError as exc:
        raise BundleError(f"{source}: {TREE}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    check_vocabulary(vocabulary, source)
    if not isinstance(model_onnx, (bytes, bytearray, memoryview)) or not len(model_onnx):
        raise BundleError(f"{source}: {MODEL}: expected the non-empty bytes of an ONNX model")
    info = {} if info is None else info
    if not isinstance(info, dict):
        raise BundleError(f"{source}: info must be a dict of plain JSON data, got {type(info).__name__}")
    payload = {
        TREE: tree_json.encode("utf-8"),
        VOCAB: json.dumps(list(vocabulary), ensure_ascii=False, indent=1).encode("utf-8"),
        MODEL: bytes(model_onnx),
    }
    if probe_npz is not None:
        payload[PROBE] = bytes(probe_npz)
    if card is not None:
        check_card(card, f"{source}: {CARD}")
        payload[CARD] = json.dumps(card, ensure_ascii=False, indent=1, sort_keys=True).encode("utf-8")
    if env is not None:
        check_card(env, f"{source}: {ENV}", "an env record")
        payload[ENV] = json.dumps(env, ensure_ascii=False, indent=1, sort_keys=True).encode("utf-8")
    manifest = {"format": FORMAT, "format_version": FORMAT_VERSION,
                "members": {name: sha256_hex(data) for name, data in payload.items()}, "info": info}
    try:
        manifest_bytes = json.dumps(manifest, indent=2, sort_keys=True, allow_nan=False).encode("utf-8")
    except (TypeError, ValueError) as exc:
        raise BundleError(f"{source}: info is not plain JSON data ({exc})") from None
    for name, data in ((MANIFEST, manifest_bytes), *payload.items()):
        if len(data) > MAX_MEMBER_BYTES[name]:
            raise BundleError(f"{source}: {name}: {len(data)} bytes exceeds the cap of "
                              f"{MAX_MEMBER_BYTES[name]} bytes that readers enforce")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh, zipfile.ZipFile(fh, "w") as zf:
            for name, data in ((MANIFEST, manifest_bytes), *payload.items()):
                entry = zipfile.ZipInfo(name, date_time=_ZIP_TIME)
                entry.compress_type = zipfile.ZIP_DEFLATED
                entry.external_attr = (stat.S_IFREG | 0o644) << 16
                zf.writestr(entry, data)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; a bundle is meant to be shared
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# --- reading -----------------------------------------------------------------------------------
def read_bundle(path: str | Path) -> Bundle:
    """Open and verify a bundle; any problem is a one-line :class:`BundleError`."""
    return _read_verified(path)[0]


def _read_verified(path: str | Path) -> tuple[Bundle, dict[str, bytes]]:
    """The verified bundle and the raw bytes of its members, exactly as hashed."""
    source = str(path)
    p = Path(path)
    if not p.exists():
        raise BundleError(f"{source}: no such file")
    if not p.is_file():
        raise BundleError(f"{source}: not a file")
    try:
        zf = zipfile.ZipFile(p)
    except zipfile.BadZipFile:
        raise BundleError(f"{source}: not a cerl bundle (not a zip file)") from None
    except OSError as exc:
        raise BundleError(f"{source}: cannot read: {exc.strerror or exc}") from None
    except Exception as exc:  # zipfile raises assorted errors on malformed directories
        raise BundleError(f"{source}: not a cerl bundle (damaged zip: {_first_line(exc)})") from None
    with zf:
        entries = _checked_entries(zf, source)
        manifest_raw = _read_member(zf, entries[MANIFEST], source)
        manifest = _read_manifest(manifest_raw, source)
        for name in OPTIONAL_MEMBERS:
            if (name in entries) != (name in manifest["members"]):
                raise BundleError(f"{source}: {name}: " + ("present but not listed in the manifest" if name in entries
                                                           else "listed in the manifest but missing"))
        present = [name for name in (*MEMBERS, *OPTIONAL_MEMBERS) if name in entries]
        # Hash every member while streaming it (bounded memory) before any is held whole: a
        # small zip declaring a 1000 MiB member costs a pass over it, not 1000 MiB, when its hash
        # is wrong. The verified members are then read, and hashed again as they are (the file
        # may change between the passes).
        for name in present:
            _check_digest(name, _stream_digest(zf, entries[name], source), manifest, source)
        data = {name: _read_member(zf, entries[name], source) for name in present}
    for name in present:
        _check_digest(name, sha256_hex(data[name]), manifest, source)
    _parse_json(data[TREE], f"{source}: {TREE}")
    tree_json = data[TREE].decode("utf-8")  # valid UTF-8: it just parsed
    vocabulary = _parse_json(data[VOCAB], f"{source}: {VOCAB}")
    check_vocabulary(vocabulary, f"{source}: {VOCAB}")
    if not data[MODEL]:
        raise BundleError(f"{source}: {MODEL}: empty member")
    card = None
    if CARD in data:
        card = _parse_json(data[CARD], f"{source}: {CARD}")
        check_card(card, f"{source}: {CARD}")
    env = None
    if ENV in data:
        env = _parse_json(data[ENV], f"{source}: {ENV}")
        check_card(env, f"{source}: {ENV}", "an env record")
    bundle = Bundle(tree_json=tree_json, vocabulary=list(vocabulary), model_onnx=data[MODEL],
                    manifest=manifest, source=source, probe_npz=data.get(PROBE), card=card, env=env)
    return bundle, {MANIFEST: manifest_raw, **data}


def extract_bundle(path: str | Path, target_dir: str | Path) -> dict[str, Path]:
    """Verify the bundle, then write its members into ``target_dir`` (created if needed).

    Every destination must lie directly inside the resolved target folder; an existing file of
    the same name is replaced (a symlink there is replaced itself, never followed). Returns
    name -> path.
    """
    # The bytes the manifest's hashes were checked against, not a re-serialisation: the
    # extracted vocab.json must still match its sha256 in the extracted manifest.json.
    _, contents = _read_verified(path)
    target = Path(target_dir)
    target.mkdir(parents=True, exist_ok=True)
    root = target.resolve()
    written: dict[str, Path] = {}
    # The names are the fixed MANIFEST, MEMBERS and OPTIONAL_MEMBERS constants (read_bundle refuses any other
    # member), so ``root / name`` is always directly inside the target folder.
    for name, data in contents.items():
        dest = root / name
        fd, tmp = tempfile.mkstemp(dir=root, prefix=f".{name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
            os.replace(tmp, dest)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        written[name] = dest
    return written


# --- checks ------------------------------------------------------------------------------------
def _checked_entries(zf: zipfile.ZipFile, source: str) -> dict[str, zipfile.ZipInfo]:
    infos = zf.infolist()
    if len(infos) > MAX_ENTRIES:
        raise BundleError(f"{source}: {len(infos)} zip entries; a cerl bundle has at most {1 + len(MEMBERS) + len(OPTIONAL_MEMBERS)}")
    entries: dict[str, zipfile.ZipInfo] = {}
    # Path safety first, for every entry: a hostile name is reported as such, not as "unknown".
    for info in infos:
        _check_name(info.filename, source)
        mode = info.external_attr >> 16
        if stat.S_ISLNK(mode):
            raise BundleError(f"{source}: {info.filename}: symlink entry; refusing")
        if info.is_dir() or stat.S_ISDIR(mode):
            raise BundleError(f"{source}: {info.filename}: directory entry; a bundle has no folders")
        if info.flag_bits & 0x1:
            raise BundleError(f"{source}: {info.filename}: encrypted entry; refusing")
        if info.filename in entries:
            raise BundleError(f"{source}: {info.filename}: appears twice in the zip")
        entries[info.filename] = info
    allowed = (MANIFEST, *MEMBERS, *OPTIONAL_MEMBERS)
    for name, info in entries.items():
        if name not in allowed:
            raise BundleError(f"{source}: {name}: unknown member (a bundle holds {', '.join((MANIFEST, *MEMBERS))}"
                              f" and optionally {', '.join(OPTIONAL_MEMBERS)})")
        if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            raise BundleError(f"{source}: {name}: unsupported zip compression method {info.compress_type}")
        if info.file_size > MAX_MEMBER_BYTES[name]:
            raise BundleError(f"{source}: {name}: {info.file_size} bytes uncompressed exceeds the cap of "
                              f"{MAX_MEMBER_BYTES[name]} bytes; refusing")
    for name in (MANIFEST, *MEMBERS):
        if name not in entries:
            raise BundleError(f"{source}: {name}: missing member")
    return entries


def _check_name(name: str, source: str) -> None:
    shown = name if name.isprintable() else repr(name)
    if not name or "\x00" in name:
        raise BundleError(f"{source}: {shown!r}: empty or NUL in member name; refusing")
    if not name.isprintable():  # every later message names the member: it must not reach a terminal raw
        raise BundleError(f"{source}: {shown}: control characters in member name; refusing")
    if "\\" in name:
        raise BundleError(f"{source}: {shown}: backslash in member path; refusing")
    if name.startswith("/") or (len(name) >= 2 and name[1] == ":"):
        raise BundleError(f"{source}: {shown}: absolute member path; refusing")
    parts = name.split("/")
    if ".." in parts:
        raise BundleError(f"{source}: {shown}: '..' in member path (would escape the target folder); refusing")
    if any(part in ("", ".") for part in parts[:-1]) or parts[-1] == ".":
        raise BundleError(f"{source}: {shown}: irregular member path; refusing")


def _chunks(zf: zipfile.ZipFile, info: zipfile.ZipInfo, source: str):
    """The member's bytes in pieces of at most 1 MiB: never more than its cap, whatever the header says."""
    cap = MAX_MEMBER_BYTES[info.filename]
    total = 0
    try:
        with zf.open(info) as fh:
            while True:
                chunk = fh.read(min(_CHUNK, cap + 1 - total))
                if not chunk:
                    return
                total += len(chunk)
                if total > cap:
                    raise BundleError(f"{source}: {info.filename}: more than {cap} bytes uncompressed; refusing")
                yield chunk
    except BundleError:
        raise
    except (zipfile.BadZipFile, zlib.error, EOFError, ValueError, NotImplementedError, OSError) as exc:
        raise BundleError(f"{source}: {info.filename}: damaged zip data ({_first_line(exc)})") from None


def _stream_digest(zf: zipfile.ZipFile, info: zipfile.ZipInfo, source: str) -> str:
    """sha256 hex of the member, read in bounded pieces and never held whole."""
    digest = hashlib.sha256()
    for chunk in _chunks(zf, info, source):
        digest.update(chunk)
    return digest.hexdigest()


def _check_digest(name: str, actual: str, manifest: dict[str, Any], source: str) -> None:
    expected = manifest["members"][name]
    if not hmac.compare_digest(actual, expected):
        raise BundleError(f"{source}: {name}: sha256 mismatch (manifest {expected[:16]}..., "
                          f"content {actual[:16]}...): the bundle was modified or damaged")


def _read_member(zf: zipfile.ZipFile, info: zipfile.ZipInfo, source: str) -> bytes:
    """The member's bytes: pieces go into one growing buffer (not a list of pieces, then a join)."""
    buffer = bytearray()
    for chunk in _chunks(zf, info, source):
        buffer += chunk
    return bytes(buffer)  # a second copy for a moment, of a member whose hash has been checked


def _read_manifest(raw: bytes, source: str) -> dict[str, Any]:
    where = f"{source}: {MANIFEST}"
    manifest = _parse_json(raw, where)
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise BundleError(f"{where}: not a cerl bundle manifest (no \"format\": \"{FORMAT}\")")
    version = manifest.get("format_version")
    if type(version) is not int or version != FORMAT_VERSION:
        raise BundleError(f"{where}: bundle format version {version!r}, this version reads {FORMAT_VERSION}")
    members = manifest.get("members")
    if not isinstance(members, dict):
        raise BundleError(f"{where}: \"members\" must map member names to sha256 digests")
    for name in members:
        if name not in (*MEMBERS, *OPTIONAL_MEMBERS):
            raise BundleError(f"{where}: lists unknown member {name!r} (expected {', '.join(MEMBERS)}, "
                              f"optionally {', '.join(OPTIONAL_MEMBERS)})")
    for name in (*MEMBERS, *(m for m in OPTIONAL_MEMBERS if m in members)):
        digest = members.get(name)
        if name not in members:
            raise BundleError(f"{where}: does not list member {name}")
        if not (isinstance(digest, str) and len(digest) == 64 and all(c in "0123456789abcdef" for c in digest)):
            raise BundleError(f"{where}: {name}: sha256 must be 64 lowercase hex digits, got {digest!r}")
    if not isinstance(manifest.get("info", {}), dict):
        raise BundleError(f"{where}: \"info\" must be an object")
    _check_info_text(manifest.get("info", {}), where)
    manifest.setdefault("info", {})
    return manifest


def _check_info_text(info: dict, where: str) -> None:
    """Every key and string in ``info`` is printable text (it is shown by the CLIs)."""
    stack: list[tuple[str, Any]] = [("$.info", info)]
    while stack:
        path, value = stack.pop()
        if isinstance(value, str):
            problem = safe_json.text_problem(value)
            if problem:
                raise BundleError(f"{where}: {path}: the text {problem}")
        elif isinstance(value, dict):
            for key, item in value.items():
                problem = safe_json.text_problem(key)
                if problem:
                    raise BundleError(f"{where}: {path}: a key {problem}")
                stack.append((safe_json.json_path_key(path, key), item))
        elif isinstance(value, list):
            stack.extend((f"{path}[{i}]", item) for i, item in enumerate(value))


def _parse_json(raw: bytes, where: str) -> Any:
    """A member's UTF-8 JSON, or a one-line :class:`BundleError` naming ``where``."""
    try:
        # strict: NaN, 5,000-digit integers and 100k '[' are invalid JSON, not ValueError/RecursionError
        return safe_json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BundleError(f"{where}: not valid UTF-8 JSON ({_first_line(exc)})") from None


def check_vocabulary(vocabulary: Any, where: str, error: type[CerlError] = BundleError) -> None:
    """What a deployable vocabulary is: a non-empty list of at most :data:`MAX_VOCABULARY` distinct,
    non-empty query strings of printable text (no lone surrogate, control character or terminal
    escape: see :func:`cerl_deploy.safe_json.text_problem`). The one check for ``vocab.json``, a
    model's ``cerl.vocabulary`` and a checkpoint's vocabulary; ``error`` is the class raised."""
    if (not isinstance(vocabulary, (list, tuple)) or not vocabulary
            or not all(isinstance(q, str) and q for q in vocabulary)):
        raise error(f"{where}: the vocabulary must be a non-empty list of query strings")
    if len(vocabulary) > MAX_VOCABULARY:
        raise error(f"{where}: the vocabulary lists {len(vocabulary):,} queries; at most {MAX_VOCABULARY:,}")
    for i, query in enumerate(vocabulary):
        problem = safe_json.text_problem(query)
        if problem:
            raise error(f"{where}: $[{i}]: the query {problem}")
    if len(set(vocabulary)) != len(vocabulary):
        dup = next(q for i, q in enumerate(vocabulary) if q in vocabulary[:i])
        raise error(f"{where}: the vocabulary lists the query {dup[:80]!r} twice")


def check_card(card: Any, where: str, what: str = "a model card") -> None:
    """What a model card (or an env record) is: a JSON object of plain data (strings, finite numbers,
    booleans, null, lists and objects with string keys), nested at most :data:`MAX_CARD_DEPTH` deep."""
    if not isinstance(card, dict):
        raise BundleError(f"{where}: {what} must be a JSON object, got {_json_type(card)}")
    stack = [(card, 1, "$")]
    while stack:  # iterative: a hostile card cannot exhaust the recursion limit here
        value, depth, path = stack.pop()
        if isinstance(value, (dict, list)):
            if depth > MAX_CARD_DEPTH:
                raise BundleError(f"{where}: {path}: nested deeper than {MAX_CARD_DEPTH} levels")
            if isinstance(value, dict):
                if not all(isinstance(key, str) for key in value):
                    raise BundleError(f"{where}: {path}: object keys must be strings")
                stack += [(item, depth + 1, f"{path}.{_shown_key(key)}") for key, item in value.items()]
            else:
                stack += [(item, depth + 1, f"{path}[{i}]") for i, item in enumerate(value)]
        elif isinstance(value, float) and not math.isfinite(value):
            raise BundleError(f"{where}: {path}: {value} is not plain JSON (write null)")
        elif not (value is None or isinstance(value, (str, int, float, bool))):
            raise BundleError(f"{where}: {path}: a value of type {type(value).__name__} is not plain JSON data")


def _shown_key(key: str) -> str:
    """A key as an error line may show it: printable, short, on one line."""
    shown = key if key.isprintable() and key.isidentifier() else json.dumps(key)
    return shown if len(shown) <= 60 else shown[:57] + "..."


def _json_type(value: Any) -> str:
    names = {list: "a list", str: "a string", bool: "a boolean", int: "a number", float: "a number", type(None): "null"}
    return names.get(type(value), type(value).__name__)


def _first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0][:300] if lines else type(exc).__name__


__all__ = ["Bundle", "BundleError", "CARD", "ENV", "FORMAT", "FORMAT_VERSION", "MANIFEST", "MAX_MEMBER_BYTES", "MEMBERS",
           "MODEL", "OPTIONAL_MEMBERS", "PROBE", "TREE", "VOCAB", "check_card", "extract_bundle", "read_bundle", "sha256_hex",
           "write_bundle"]
