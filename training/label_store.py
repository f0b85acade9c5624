"""The persistent label store: every expert label ever bought, i.e. the expert dataset D_sup.

One SQLite file holds the labels with the image, the query, the label, where it came from (the
expert's name, its raw response, the env's text context, episode and step) and when. A label is
written and committed before anyone uses it, so a crash never loses a label that was paid for and
asking again for the same (image, query) from the same expert is a lookup, not a purchase.

Schema (format ``cerl-labels``, version 1)::

    meta    (key TEXT PRIMARY KEY, value TEXT)         -- format, format_version
    images  (key TEXT PRIMARY KEY, height, width, pixels BLOB)
    labels  (id, image_key -> images.key, query, label 0/1, source, raw, context,
             episode, step, created, UNIQUE (image_key, query, source))

``image_key`` is the sha256 of the image's shape and raw uint8 bytes, so identical observations
dedupe. Images live in their own table because one env step asks several queries about the same
frame: the pixels are stored once per frame, not once per label.

## Durability
The database runs in WAL journal mode with ``synchronous=FULL``. In WAL mode a commit appends to
the ``-wal`` file; once ``COMMIT`` returns, the data is in the operating system, so killing the
process (even ``kill -9``) loses nothing committed, with either ``NORMAL`` or ``FULL``. ``FULL``
also fsyncs the WAL at every commit, so a committed label survives a power loss or OS crash too.
That costs one fsync per commit (milliseconds, and :meth:`LabelStore.add_many` commits a batch at
once) against a label that costs seconds of VLM time or money, so ``FULL`` is the default;
``synchronous="NORMAL"`` is there for throwaway stores. WAL also lets readers (an evaluation, a
second trainer) read while a writer commits. It needs a local filesystem (not NFS).
"""

from __future__ import annotations

import hashlib
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Iterator, Sequence

import numpy as np

from cerl_deploy.errors import CerlError
from cerl_deploy.experts.base import check_image

if TYPE_CHECKING:  # experts.py imports this module; the types only flow the other way at runtime
    from cerl_deploy.experts.base import ExpertAnswer, LabelRequest

FORMAT = "cerl-labels"
FORMAT_VERSION = 1
BUSY_TIMEOUT_S = 30.0
"""How long a writer waits for another connection's write transaction before giving up."""

_SCHEMA = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE images (
    key TEXT PRIMARY KEY,
    height INTEGER NOT NULL,
    width INTEGER NOT NULL,
    pixels BLOB NOT NULL
);
CREATE TABLE labels (
    id INTEGER PRIMARY KEY,
    image_key TEXT NOT NULL REFERENCES images(key),
    query TEXT NOT NULL,
    label INTEGER NOT NULL CHECK (label IN (0, 1)),
    source TEXT NOT NULL,
    raw TEXT NOT NULL DEFAULT '',
    context TEXT NOT NULL DEFAULT '',
    episode INTEGER NOT NULL DEFAULT -1,
    step INTEGER NOT NULL DEFAULT -1,
    created REAL NOT NULL,
    UNIQUE (image_key, query, source)
);
CREATE INDEX labels_by_source ON labels (source);
"""


class LabelStoreError(CerlError):
    """A file that is not a usable label store, or a request the store cannot serve."""


@dataclass(frozen=True, eq=False)
class LabelRow:
    """One stored label, as :meth:`LabelStore.iter_rows` yields it."""

    id: int
    image: np.ndarray
    query: str
    label: bool
    source: str
    raw: str
    context: str
    episode: int
    step: int
    created: float
    image_key: str  # images.key (:meth:`LabelStore.image_key` of ``image``)


class LabelStore:
    """The SQLite label store (see the module docstring). Open with :meth:`open`, use as a
    context manager or call :meth:`close`."""

    def __init__(self, path: str | Path, *, synchronous: str = "FULL"):
        if synchronous not in ("FULL", "NORMAL"):
            raise ValueError(f"synchronous must be 'FULL' or 'NORMAL', got {synchronous!r}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            # isolation_level=None: no implicit transactions; every write below says BEGIN/COMMIT.
            self._db = sqlite3.connect(self.path, timeout=BUSY_TIMEOUT_S, isolation_level=None)
        except sqlite3.Error as exc:
            raise LabelStoreError(f"{self.path}: cannot open the label store ({exc})") from None
        try:
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute(f"PRAGMA synchronous={synchronous}")
            self._db.execute("PRAGMA foreign_keys=ON")
            self._init_schema()
        except sqlite3.DatabaseError as exc:
            self._db.close()
            raise LabelStoreError(f"{self.path}: not a label store ({exc})") from None
        except LabelStoreError:
            self._db.close()
            raise

    @classmethod
    def open(cls, path: str | Path, *, synchronous: str = "FULL") -> "LabelStore":
        """Open the store at ``path``, creating an empty one if the file does not exist."""
        return cls(path, synchronous=synchronous)

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> "LabelStore":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    # --- schema --------------------------------------------------------------------------------
    def _tables(self) -> set[str]:
        return {r[0] for r in self._db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}

    def _init_schema(self) -> None:
        if not self._tables():
            # Two processes may create the same new store at once: decide under the write lock.
            self._db.execute("BEGIN IMMEDIATE")
            try:
                if not self._tables():
                    for statement in _SCHEMA.strip().split(";\n"):
                        self._db.execute(statement)
                    self._db.executemany(
                        "INSERT INTO meta (key, value) VALUES (?, ?)",
                        [("format", FORMAT), ("format_version", str(FORMAT_VERSION))],
                    )
                self._db.execute("COMMIT")
            except BaseException:
                self._rollback()
                raise
        self._check_format()

    def _check_format(self) -> None:
        if "meta" not in self._tables():
            raise LabelStoreError(f"{self.path}: an SQLite database with another schema, not a label store")
        meta = dict(self._db.execute("SELECT key, value FROM meta"))
        if meta.get("format") != FORMAT:
            raise LabelStoreError(f"{self.path}: format {meta.get('format')!r}, expected {FORMAT!r}")
        if meta.get("format_version") != str(FORMAT_VERSION):
            raise LabelStoreError(
                f"{self.path}: label store format version {meta.get('format_version')}, "
                f"this cerl-deploy reads version {FORMAT_VERSION}"
            )

    # --- keys and lookups ----------------------------------------------------------------------
    @staticmethod
    def image_key(image: np.ndarray) -> str:
        """The dedup key of an image: sha256 hex of its shape and raw uint8 bytes."""
        image = check_image(image)
        digest = hashlib.sha256(f"{image.shape[0]}x{image.shape[1]}x3:".encode())
        digest.update(image.data)
        return digest.hexdigest()

    def lookup(self, image: np.ndarray, query: str, source: str) -> bool | None:
        """The stored label of ``(image, query)`` from ``source``, or None if there is none."""
        return self.lookup_key(self.image_key(image), query, source)

    def lookup_key(self, image_key: str, query: str, source: str) -> bool | None:
        """:meth:`lookup` by a precomputed :meth:`image_key`."""
        row = self._db.execute(
            "SELECT label FROM labels WHERE image_key = ? AND query = ? AND source = ?",
            (image_key, query, source),
        ).fetchone()
        return None if row is None else bool(row[0])

    def count(self, source: str | None = None) -> int:
        """Number of stored labels, from ``source`` only if given."""
        if source is None:
            return self._db.execute("SELECT COUNT(*) FROM labels").fetchone()[0]
        return self._db.execute("SELECT COUNT(*) FROM labels WHERE source = ?", (source,)).fetchone()[0]

    # --- writes --------------------------------------------------------------------------------
    def add(self, request: "LabelRequest", answer: "ExpertAnswer", source: str) -> bool:
        """Store one label and commit; return the label now stored (see :meth:`add_many`)."""
        return self.add_many([request], [answer], source)[0]

    def add_many(
        self, requests: Sequence["LabelRequest"], answers: Sequence["ExpertAnswer"], source: str
    ) -> list[bool]:
        """Store labels in one transaction and commit before returning.

        A label already stored for the same (image, query, source) is kept (INSERT OR IGNORE):
        the first answer bought is the one D_sup holds. The return value is the label stored for
        each request, which is what a caller must use so that its decisions match D_sup.
        """
        if len(requests) != len(answers):
            raise ValueError(f"{len(requests)} requests but {len(answers)} answers")
        rows = [(check_image(r.image), self.image_key(r.image), r, a) for r, a in zip(requests, answers)]
        now = time.time()
        self._db.execute("BEGIN IMMEDIATE")
        try:
            stored = [self._insert(image, key, r, a, source, now) for image, key, r, a in rows]
            self._db.execute("COMMIT")
        except BaseException:
            self._rollback()
            raise
        return stored

    def _insert(self, image: np.ndarray, key: str, request: "LabelRequest", answer: "ExpertAnswer",
                source: str, now: float) -> bool:
        self._db.execute(
            "INSERT OR IGNORE INTO images (key, height, width, pixels) VALUES (?, ?, ?, ?)",
            (key, image.shape[0], image.shape[1], image.tobytes()),
        )
        self._db.execute(
            "INSERT OR IGNORE INTO labels (image_key, query, label, source, raw, context, episode, step, created)"
            " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (key, request.query, int(bool(answer.label)), source, answer.raw, request.context,
             int(request.episode), int(request.step), now),
        )
        stored = self.lookup_key(key, request.query, source)
        assert stored is not None  # just inserted (or already there) inside this transaction
        return stored

    def _rollback(self) -> None:
        # SQLite may already have rolled back by itself (disk full, I/O error).
        if self._db.in_transaction:
            self._db.execute("ROLLBACK")

    # --- reading the dataset -------------------------------------------------------------------
    def _select(self, columns: str, source: str | None) -> sqlite3.Cursor:
        sql = f"SELECT {columns} FROM labels JOIN images ON images.key = labels.image_key"
        if source is None:
            return self._db.execute(sql + " ORDER BY labels.id")
        return self._db.execute(sql + " WHERE labels.source = ? ORDER BY labels.id", (source,))

    def iter_rows(self, source: str | None = None) -> Iterator[LabelRow]:
        """Every stored label in insertion order, with its image and provenance."""
        columns = ("labels.id, height, width, pixels, query, label, source, raw, context, "
                   "episode, step, created, image_key")
        for id_, h, w, pixels, query, label, src, raw, context, episode, step, created, key in self._select(columns, source):
            image = np.frombuffer(pixels, np.uint8).reshape(h, w, 3)
            yield LabelRow(id_, image, query, bool(label), src, raw, context, episode, step, created, key)

    def dataset(self, source: str | None = None) -> tuple[np.ndarray, list[str], np.ndarray]:
        """D_sup as arrays: ``(images uint8 [N, H, W, 3], queries, labels bool [N])``.

        All images must share one shape (a store per image size); an empty store gives
        ``[0, 0, 0, 3]`` images.
        """
        sizes = self._select("height, width", source).fetchall()  # first without the pixels
        shapes = sorted(set(sizes))
        if len(shapes) > 1:
            raise LabelStoreError(
                f"{self.path}: images of {len(shapes)} shapes {shapes[:3]} in one dataset; "
                "keep one label store per image size"
            )
        h, w = shapes[0] if shapes else (0, 0)
        # one image blob at a time into the array: D_sup is held once, not twice
        images = np.empty((len(sizes), h, w, 3), np.uint8)
        queries, labels = [], np.empty(len(sizes), dtype=np.bool_)
        rows = self._select("pixels, query, label", source)
        for i, (pixels, query, label) in zip(range(len(sizes)), rows):  # rows added since then come last
            images[i] = np.frombuffer(pixels, np.uint8).reshape(h, w, 3)
            queries.append(query)
            labels[i] = bool(label)
        return images, queries, labels

    def integrity_check(self) -> str:
        """SQLite's ``PRAGMA integrity_check`` verdict (``"ok"`` for a sound file)."""
        return "\n".join(r[0] for r in self._db.execute("PRAGMA integrity_check"))
