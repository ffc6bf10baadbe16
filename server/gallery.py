"""The enrolled gallery: SQLite (WAL) on disk, an in-memory embedding index for matching.

Every embedding is stored with the id of the model that produced it, and matching only ever
compares embeddings of one model: vectors of different networks live in different spaces.
Writes are single transactions committed with ``synchronous=FULL``, so an enrollment is
all-or-nothing and an acknowledged one survives ``kill -9``.

The store is the truth; each model's index (:mod:`activeface.server.index`: exact up to
``exact_max_embeddings`` vectors, HNSW above) is rebuilt from it at start and updated after each
commit, writes serialised by one writer lock. Reads take no gallery lock: each thread reads
through its own SQLite connection (WAL readers never wait on the writer), and the index's
search is lock-free. A match resolves the index's labels (embedding row ids) to identities in
the store, so an identity deleted (committed) is never returned, even by a search that raced
the index update.

Lookups by id use the primary keys; ``count`` reads a total kept by triggers in the same
transaction as the rows (``totals``), not a scan; ``list_page`` pages by the key
``(created_at, id)`` (an index), so a page costs O(log n + limit) and concurrent writes neither
repeat nor skip an identity that exists for the whole paging.

Names are stored in Unicode NFC and are unique under :func:`name_key` (the case-folded NFC
form), so "José" in NFC and in NFD, or "Alice" and "alice", are one name. The key is a column
of its own (``name_key``), added to and filled in for galleries written before it existed.
"""

from __future__ import annotations

import base64
import binascii
import logging
import sqlite3
import threading
import unicodedata
import uuid
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from activeface.server.errors import ApiError, DuplicateName, IdentityNotFound, InvalidName
from activeface.server.index import (
    NO_LABEL,
    EmbeddingIndex,
    ExactIndex,
    HnswIndex,
    IndexKind,
    ProgressCallback,
)

log = logging.getLogger(__name__)

EMBEDDING_DIM = 128
MAX_NAME_LENGTH = 100

_SCHEMA = """
CREATE TABLE IF NOT EXISTS identities (
    id TEXT PRIMARY KEY,
    name TEXT NOT NULL UNIQUE,
    created_at TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS embeddings (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    identity_id TEXT NOT NULL REFERENCES identities(id) ON DELETE CASCADE,
    model_id TEXT NOT NULL,
    vector BLOB NOT NULL,
    created_at TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS embeddings_by_identity ON embeddings(identity_id);
"""

#: Row totals kept by triggers, in the transaction that inserts or deletes the rows (cascaded
#: deletes fire them too), so ``count`` is one primary-key read. Any writer of the file keeps
#: them, an older server included, once a server of this version has created them.
_TOTALS = """
CREATE TABLE IF NOT EXISTS totals (name TEXT PRIMARY KEY, value INTEGER NOT NULL);
INSERT OR IGNORE INTO totals VALUES ('identities', (SELECT COUNT(*) FROM identities));
INSERT OR IGNORE INTO totals VALUES ('embeddings', (SELECT COUNT(*) FROM embeddings));
CREATE TRIGGER IF NOT EXISTS identities_added AFTER INSERT ON identities
    BEGIN UPDATE totals SET value = value + 1 WHERE name = 'identities'; END;
CREATE TRIGGER IF NOT EXISTS identities_removed AFTER DELETE ON identities
    BEGIN UPDATE totals SET value = value - 1 WHERE name = 'identities'; END;
CREATE TRIGGER IF NOT EXISTS embeddings_added AFTER INSERT ON embeddings
    BEGIN UPDATE totals SET value = value + 1 WHERE name = 'embeddings'; END;
CREATE TRIGGER IF NOT EXISTS embeddings_removed AFTER DELETE ON embeddings
    BEGIN UPDATE totals SET value = value - 1 WHERE name = 'embeddings'; END;
CREATE INDEX IF NOT EXISTS identities_by_created ON identities(created_at, id);
"""

#: Up to this many embeddings of one model, the exact index; above, HNSW (``index="auto"``).
#: Measured in docs/gallery.md.
EXACT_MAX_EMBEDDINGS = 50_000

#: Embeddings a match asks the index for first; more (x4 each time) while they all belong to
#: one identity, until a runner-up is found or the index has no more.
MATCH_CANDIDATES = 8

#: Rows read per batch while the indexes are rebuilt.
_LOAD_BATCH = 16_384

#: Largest ``list_page`` limit.
MAX_PAGE_LIMIT = 1000

IndexChoice = Literal["auto", "exact", "hnsw"]

_IDENTITY_COLUMNS = (
    "i.id, i.name, i.created_at, (SELECT COUNT(*) FROM embeddings e WHERE e.identity_id = i.id)"
)

# The scripts whose letters look alike ("a" in Latin and Cyrillic, "o" in all three): a name's
# letters from one of these must not be mixed with letters of any other script.
_CONFUSABLE_SCRIPTS = ("LATIN", "CYRILLIC", "GREEK")


@dataclass(frozen=True)
class IdentityRecord:
    id: str
    name: str
    num_images: int
    created_at: datetime


class InvalidCursor(ApiError):
    """A ``list_page`` cursor this gallery did not hand out (400)."""

    code = "invalid_cursor"


@dataclass(frozen=True)
class Match:
    """Nearest identity and runner-up (nearest other identity) for one query embedding."""

    identity_id: str
    name: str
    distance: float
    runner_up_name: str | None
    runner_up_distance: float | None


def name_key(name: str) -> str:
    """What names are compared by: the case-folded NFC form of the stripped name.

    Case folding can leave a decomposed sequence, so the folded text is put in NFC again.
    """
    return unicodedata.normalize("NFC", unicodedata.normalize("NFC", name.strip()).casefold())


def _letter_script(ch: str) -> str:
    """LATIN, CYRILLIC or GREEK from the character's Unicode name, else OTHER."""
    script = unicodedata.name(ch, "").split(" ", 1)[0]
    return script if script in _CONFUSABLE_SCRIPTS else "OTHER"


def _check_scripts(name: str) -> None:
    """Refuse letters (categories L*) of Latin, Cyrillic or Greek mixed with another script's."""
    letters: dict[str, list[str]] = {}
    for ch in name:
        if unicodedata.category(ch).startswith("L"):
            letters.setdefault(_letter_script(ch), []).append(ch)
    if len(letters) < 2 or not set(letters) & set(_CONFUSABLE_SCRIPTS):
        return
    label = {"LATIN": "Latin", "CYRILLIC": "Cyrillic", "GREEK": "Greek", "OTHER": "another script"}
    # Show the letters of the rarer script: usually the look-alike that slipped into the name.
    ordered = sorted(letters, key=lambda script: (-len(letters[script]), script))
    odd = ordered[-1]
    odd_letters = list(dict.fromkeys(letters[odd]))
    shown = ", ".join(f"{ch!r} U+{ord(ch):04X}" for ch in odd_letters)
    verb = ("is" if len(odd_letters) == 1 else "are") + (" of" if odd == "OTHER" else "")
    raise InvalidName(
        "the identity name mixes letters of different scripts, "
        f"{' and '.join(label[script] for script in ordered)} ({shown} {verb} {label[odd]}). "
        "Latin, Cyrillic and Greek letters look alike, so a name must not mix them with each "
        "other or with letters of any other script"
    )


def validate_name(name: str) -> str:
    """The identity name in NFC, stripped; raises InvalidName for an empty or long name, control
    characters, or letters of Latin, Cyrillic or Greek mixed with letters of another script."""
    cleaned = unicodedata.normalize("NFC", name).strip()
    if not cleaned:
        raise InvalidName("the identity name is empty")
    if len(cleaned) > MAX_NAME_LENGTH:
        raise InvalidName(f"the identity name is longer than {MAX_NAME_LENGTH} characters")
    if any(unicodedata.category(ch).startswith("C") for ch in cleaned):
        raise InvalidName("the identity name contains control or unassigned characters")
    _check_scripts(cleaned)
    return cleaned


_Page = tuple[list[IdentityRecord], str | None]
"""A page of identities and the next page's cursor (``Gallery.list`` shadows ``list`` there)."""

_Ranked = list[tuple[str, str, float]]
"""(identity id, name, distance) rows, nearest first."""


class Gallery:
    """Identities and their embeddings, persisted in a SQLite file (see the module docstring).

    ``index``: "auto" (exact up to ``exact_max_embeddings`` embeddings of a model, HNSW above),
    or always "exact" or "hnsw". ``progress(done, total)`` is called while a large index builds.
    """

    def __init__(
        self,
        path: Path,
        *,
        index: IndexChoice = "auto",
        exact_max_embeddings: int = EXACT_MAX_EMBEDDINGS,
        progress: ProgressCallback | None = None,
    ) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._path = path
        self._index_choice = index
        self._exact_max = exact_max_embeddings
        # The writer connection, used under the writer lock only.
        self._db = self._connect()
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        self._db.executescript(_SCHEMA)
        self._migrate()
        self._lock = threading.Lock()
        self._local = threading.local()
        self._readers: list[sqlite3.Connection] = []
        self._readers_lock = threading.Lock()  # guards the list, taken once per new thread
        self._indexes: dict[str, EmbeddingIndex] = {}
        # Per model whose HNSW index builds in the background: the index changes since the
        # build's snapshot, (labels, vectors) added or (labels, None) removed; writer lock.
        self._changes: dict[str, list[tuple[NDArray[np.int64], NDArray[np.float32] | None]]] = {}
        self._promotions: list[threading.Thread] = []
        self.rebuild_index(progress)

    def _connect(self) -> sqlite3.Connection:
        return sqlite3.connect(self._path, check_same_thread=False, isolation_level=None)

    def close(self) -> None:
        self.settle()
        with self._lock, self._readers_lock:
            for reader in self._readers:
                reader.close()
            self._readers.clear()
            self._db.close()

    def _reader(self) -> sqlite3.Connection:
        """This thread's read connection (opened on first use)."""
        reader: sqlite3.Connection | None = getattr(self._local, "db", None)
        if reader is None:
            reader = self._connect()
            reader.execute("PRAGMA query_only=ON")
            with self._readers_lock:
                self._readers.append(reader)
            self._local.db = reader
        return reader

    @contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        """``BEGIN IMMEDIATE`` ... ``COMMIT`` on the writer connection (ROLLBACK on any error);
        the caller holds the writer lock."""
        self._db.execute("BEGIN IMMEDIATE")
        try:
            yield self._db
            self._db.execute("COMMIT")
        except BaseException:
            self._db.execute("ROLLBACK")
            raise

    def _migrate(self) -> None:
        """Give every identity its ``name_key`` (the column is added to a gallery written before
        it existed, and filled in for rows without one, also rows an older server wrote), and
        create the totals, their triggers and the paging index.

        The name index is not UNIQUE: an old gallery may hold names that only differ in case or
        normalisation; they stay as they are, and ``enroll`` refuses any further one.
        """
        with self._transaction() as db:
            columns = {row[1] for row in db.execute("PRAGMA table_info(identities)")}
            if "name_key" not in columns:
                db.execute("ALTER TABLE identities ADD COLUMN name_key TEXT")
            rows = db.execute("SELECT id, name FROM identities WHERE name_key IS NULL").fetchall()
            db.executemany(
                "UPDATE identities SET name_key = ? WHERE id = ?",
                [(name_key(name), id_) for id_, name in rows],
            )
            db.execute("CREATE INDEX IF NOT EXISTS identities_by_name_key ON identities(name_key)")
            # One statement at a time: executescript would commit the open transaction.
            for statement in _TOTALS.split(";\n"):
                if statement.strip():
                    db.execute(statement)

    # -- the index ----------------------------------------------------------------------------

    def index_kind(self, model_id: str) -> IndexKind | None:
        """The kind of ``model_id``'s index; None when the model has no embeddings loaded."""
        index = self._indexes.get(model_id)
        return index.kind if index is not None else None

    def _kind_for(self, size: int) -> IndexKind:
        if self._index_choice != "auto":
            return self._index_choice
        return "exact" if size <= self._exact_max else "hnsw"

    def rebuild_index(self, progress: ProgressCallback | None = None) -> None:
        """Build every model's index from the store and swap them in (the writer lock is held:
        no write lands between the read and the swap)."""
        with self._lock:
            # Per batch of rows, arrays at once: a million 512-byte blobs held as Python objects
            # would leave the allocator's arenas behind.
            chunks: dict[str, tuple[list[NDArray[np.int64]], list[NDArray[np.float32]]]] = {}
            rows = self._db.execute("SELECT model_id, id, vector FROM embeddings ORDER BY id")
            while batch := rows.fetchmany(_LOAD_BATCH):
                by_model: dict[str, list[tuple[str, int, bytes]]] = {}
                for row in batch:
                    by_model.setdefault(row[0], []).append(row)
                for model_id, model_rows in by_model.items():
                    labels, vectors = chunks.setdefault(model_id, ([], []))
                    labels.append(np.array([label for _, label, _ in model_rows], np.int64))
                    blob = b"".join(vector for _, _, vector in model_rows)
                    vectors.append(np.frombuffer(blob, np.float32).reshape(-1, EMBEDDING_DIM))
                del batch, by_model
            indexes: dict[str, EmbeddingIndex] = {}
            for model_id, (labels, vectors) in chunks.items():
                all_labels = np.concatenate(labels)
                indexes[model_id] = _built(
                    self._kind_for(len(all_labels)), all_labels, np.concatenate(vectors), progress
                )
            self._indexes = indexes

    def _index_add(self, model_id: str, labels: list[int], embeddings: NDArray[np.float32]) -> None:
        """After a commit (writer lock held): add to ``model_id``'s index. An exact index that
        grows past ``exact_max_embeddings`` (``index="auto"``) starts an HNSW build in a
        background thread (:meth:`_promote`): matching stays exact until it is swapped in."""
        index = self._indexes.get(model_id)
        if index is None:
            index = _built(self._kind_for(len(labels)), np.empty(0, np.int64), embeddings[:0])
            self._indexes[model_id] = index
        rows = np.array(labels, np.int64)
        index.add(rows, embeddings.astype(np.float32))
        if model_id in self._changes:
            self._changes[model_id].append((rows, embeddings.astype(np.float32)))
        elif isinstance(index, ExactIndex) and self._kind_for(len(index)) == "hnsw":
            self._changes[model_id] = []
            thread = threading.Thread(
                target=self._promote, args=(model_id, *index.items()), daemon=True
            )
            self._promotions.append(thread)
            thread.start()

    def _index_remove(self, model_id: str, labels: list[int]) -> None:
        """After a commit (writer lock held): drop ``labels`` from ``model_id``'s index."""
        index = self._indexes.get(model_id)
        if index is not None:
            index.remove(np.array(labels, np.int64))
        if model_id in self._changes:
            self._changes[model_id].append((np.array(labels, np.int64), None))

    def _promote(
        self, model_id: str, labels: NDArray[np.int64], vectors: NDArray[np.float32]
    ) -> None:
        """Build an HNSW index of ``vectors`` without the writer lock (writes go on and are
        logged in ``_changes``), then, under it, replay the log and swap the index in."""
        try:
            hnsw = _built("hnsw", labels, vectors)
        except Exception:  # the exact index stays: slower matching, same answers
            log.exception("building the HNSW index of %s failed; matching stays exact", model_id)
            with self._lock:
                del self._changes[model_id]
            return
        with self._lock:
            for changed, added in self._changes.pop(model_id):
                if added is None:
                    hnsw.remove(changed)
                else:
                    hnsw.add(changed, added)
            self._indexes[model_id] = hnsw

    def settle(self, timeout_s: float | None = None) -> bool:
        """Wait until background index builds have finished; whether they have."""
        for thread in list(self._promotions):
            thread.join(timeout_s)
        return not any(thread.is_alive() for thread in self._promotions)

    # -- writes -------------------------------------------------------------------------------

    def enroll(self, name: str, model_id: str, embeddings: NDArray[np.float32]) -> IdentityRecord:
        """Create identity ``name`` with ``embeddings`` (n, 128) in one transaction.

        Raises DuplicateName when an identity has the same :func:`name_key`; the check runs in
        the write transaction (``BEGIN IMMEDIATE`` holds SQLite's write lock), so no other
        writer can slip the same name in between.
        """
        return self.enroll_many([(name, embeddings)], model_id)[0]

    def enroll_many(
        self, people: Sequence[tuple[str, NDArray[np.float32]]], model_id: str
    ) -> list[IdentityRecord]:
        """Create one identity per ``(name, embeddings (n, 128))``, all in one transaction: all
        are stored or none (a duplicate or invalid one refuses the whole batch). For imports:
        one commit (one fsync) for the batch, one index update."""
        checked = []
        for name, embeddings in people:
            cleaned = validate_name(name)
            _check_embeddings(embeddings)
            checked.append((cleaned, name_key(cleaned), embeddings.astype(np.float32)))
        created_at = datetime.now(timezone.utc)
        records: list[IdentityRecord] = []
        added: list[int] = []
        with self._lock:
            try:
                with self._transaction() as db:
                    for cleaned, key, embeddings in checked:
                        identity_id = uuid.uuid4().hex
                        _refuse_duplicate(db, key)
                        db.execute(
                            "INSERT INTO identities (id, name, name_key, created_at)"
                            " VALUES (?, ?, ?, ?)",
                            (identity_id, cleaned, key, created_at.isoformat()),
                        )
                        added += _insert_embeddings(
                            db, identity_id, model_id, embeddings, created_at
                        )
                        records.append(
                            IdentityRecord(identity_id, cleaned, len(embeddings), created_at)
                        )
            except sqlite3.IntegrityError:  # the UNIQUE name, where name_key did not catch it
                which = repr(checked[0][0]) if len(checked) == 1 else "one of these names"
                raise DuplicateName(f"an identity named {which} exists already") from None
            if checked:
                self._index_add(model_id, added, np.concatenate([e for _, _, e in checked]))
        return records

    def add_images(
        self, identity_id: str, model_id: str, embeddings: NDArray[np.float32]
    ) -> IdentityRecord:
        """Add ``embeddings`` (n, 128) to an existing identity in one transaction."""
        _check_embeddings(embeddings)
        rows = embeddings.astype(np.float32)
        created_at = datetime.now(timezone.utc)
        with self._lock:
            with self._transaction() as db:
                if (
                    db.execute("SELECT 1 FROM identities WHERE id = ?", (identity_id,)).fetchone()
                    is None
                ):
                    raise IdentityNotFound(f"no identity with id {identity_id!r}")
                added = _insert_embeddings(db, identity_id, model_id, rows, created_at)
            self._index_add(model_id, added, rows)
        return self.get(identity_id)

    def delete(self, identity_id: str) -> None:
        """Delete the identity and its embeddings (one transaction), then drop them from the
        indexes."""
        with self._lock:
            with self._transaction() as db:
                owned = db.execute(
                    "SELECT model_id, id FROM embeddings WHERE identity_id = ?", (identity_id,)
                ).fetchall()
                if db.execute("DELETE FROM identities WHERE id = ?", (identity_id,)).rowcount == 0:
                    raise IdentityNotFound(f"no identity with id {identity_id!r}")
            by_model: dict[str, list[int]] = {}
            for model_id, label in owned:
                by_model.setdefault(model_id, []).append(label)
            for model_id, labels in by_model.items():
                self._index_remove(model_id, labels)

    # -- reads (no gallery lock) --------------------------------------------------------------

    def list(self) -> list[IdentityRecord]:
        """Every identity, ordered by (created_at, name). The HTTP listing; see
        :meth:`list_page` for a bounded one."""
        rows = self._reader().execute(
            f"SELECT {_IDENTITY_COLUMNS} FROM identities i ORDER BY i.created_at, i.name"
        )
        return [_record(row) for row in rows]

    def list_page(self, limit: int, cursor: str | None = None) -> _Page:
        """Up to ``limit`` (1..:data:`MAX_PAGE_LIMIT`) identities after ``cursor`` (None: from
        the first), ordered by (created_at, id); and the cursor of the next page (None after the
        last). Raises InvalidCursor for a cursor not handed out by this method."""
        if not 1 <= limit <= MAX_PAGE_LIMIT:
            raise ValueError(f"limit must be in 1..{MAX_PAGE_LIMIT}, got {limit}")
        after = _decode_cursor(cursor) if cursor is not None else ("", "")
        query = (
            f"SELECT {_IDENTITY_COLUMNS} FROM identities i WHERE (i.created_at, i.id) > (?, ?)"
            " ORDER BY i.created_at, i.id LIMIT ?"
        )
        rows = self._reader().execute(query, (*after, limit + 1)).fetchall()
        page = rows[:limit]
        if len(rows) <= limit:
            return [_record(row) for row in page], None
        last_id, _, last_created_at, _ = page[-1]
        return [_record(row) for row in page], _encode_cursor(last_created_at, last_id)

    def get(self, identity_id: str) -> IdentityRecord:
        """The identity with ``identity_id`` (a primary-key lookup); IdentityNotFound if none."""
        row = (
            self._reader()
            .execute(f"SELECT {_IDENTITY_COLUMNS} FROM identities i WHERE i.id = ?", (identity_id,))
            .fetchone()
        )
        if row is None:
            raise IdentityNotFound(f"no identity with id {identity_id!r}")
        return _record(row)

    def count(self) -> int:
        """Identities in the store (the trigger-kept total)."""
        return self._total("identities")

    def embedding_count(self) -> int:
        """Embeddings in the store, all models (the trigger-kept total)."""
        return self._total("embeddings")

    def _total(self, name: str) -> int:
        row = self._reader().execute("SELECT value FROM totals WHERE name = ?", (name,)).fetchone()
        return int(row[0])

    def match(self, embedding: NDArray[np.float32], model_id: str) -> Match | None:
        """Nearest identity among embeddings of ``model_id`` (eq. 2); None if there are none.

        An identity's distance is its closest enrolled embedding; the runner-up is the nearest
        other identity. Candidates come from the model's index (nearest first) and are resolved
        to identities in the store, which drops any deleted since the index was read.
        """
        index = self._indexes.get(model_id)
        if index is None:
            return None
        query = np.asarray(embedding, np.float32)[None, :]
        k = MATCH_CANDIDATES
        while True:
            labels, distances = index.search(query, k)
            found = labels[0] != NO_LABEL
            ranked = self._resolved(labels[0][found], distances[0][found])
            exhausted = int(found.sum()) < k or k >= len(index)
            best = ranked[0] if ranked else None
            runner_up = next((r for r in ranked if best and r[0] != best[0]), None)
            if runner_up is not None or exhausted:
                break
            k *= 4
        if best is None:
            return None
        return Match(
            identity_id=best[0],
            name=best[1],
            distance=best[2],
            runner_up_name=runner_up[1] if runner_up else None,
            runner_up_distance=runner_up[2] if runner_up else None,
        )

    def _resolved(self, labels: NDArray[np.int64], distances: NDArray[np.float32]) -> _Ranked:
        """(identity id, name, distance) of the embeddings ``labels`` still in the store, in the
        order given."""
        owners: dict[int, tuple[str, str]] = {}
        wanted = labels.tolist()
        # In slices: older SQLite builds allow at most 999 parameters in a statement.
        for start in range(0, len(wanted), 500):
            part = wanted[start : start + 500]
            rows = self._reader().execute(
                "SELECT e.id, i.id, i.name FROM embeddings e JOIN identities i"
                f" ON i.id = e.identity_id WHERE e.id IN ({','.join('?' * len(part))})",
                part,
            )
            owners.update((label, (identity_id, name)) for label, identity_id, name in rows)
        return [
            (*owners[label], float(distance))
            for label, distance in zip(labels.tolist(), distances.tolist(), strict=True)
            if label in owners
        ]


def _built(
    kind: IndexKind,
    labels: NDArray[np.int64],
    vectors: NDArray[np.float32],
    progress: ProgressCallback | None = None,
) -> EmbeddingIndex:
    """An index of ``kind`` holding ``vectors`` (n, 128) under ``labels`` (n,)."""
    if kind == "exact":
        exact = ExactIndex(EMBEDDING_DIM)
        exact.add(labels, vectors)
        return exact
    hnsw = HnswIndex(EMBEDDING_DIM)
    hnsw.add(labels, vectors, progress)
    return hnsw


def _refuse_duplicate(db: sqlite3.Connection, key: str) -> None:
    existing = db.execute(
        "SELECT name FROM identities WHERE name_key = ? LIMIT 1", (key,)
    ).fetchone()
    if existing is not None:
        raise DuplicateName(
            f"an identity named {existing[0]!r} exists already (names are compared "
            "in Unicode NFC, ignoring case)"
        )


def _insert_embeddings(
    db: sqlite3.Connection,
    identity_id: str,
    model_id: str,
    embeddings: NDArray[np.float32],
    created_at: datetime,
) -> list[int]:
    """Insert the rows; their row ids (the index labels), in order."""
    labels = []
    for vector in embeddings:
        cursor = db.execute(
            "INSERT INTO embeddings (identity_id, model_id, vector, created_at)"
            " VALUES (?, ?, ?, ?)",
            (identity_id, model_id, vector.astype(np.float32).tobytes(), created_at.isoformat()),
        )
        assert cursor.lastrowid is not None
        labels.append(cursor.lastrowid)
    return labels


def _record(row: tuple[str, str, str, int]) -> IdentityRecord:
    id_, name, created, count = row
    return IdentityRecord(id_, name, count, datetime.fromisoformat(created))


def _encode_cursor(created_at: str, identity_id: str) -> str:
    return base64.urlsafe_b64encode(f"{created_at}\n{identity_id}".encode()).decode()


def _decode_cursor(cursor: str) -> tuple[str, str]:
    try:
        created_at, identity_id = base64.urlsafe_b64decode(cursor.encode()).decode().split("\n")
    except (binascii.Error, UnicodeError, ValueError):
        raise InvalidCursor(f"not a cursor of this listing: {cursor[:64]!r}") from None
    return created_at, identity_id


def _check_embeddings(embeddings: NDArray[np.float32]) -> None:
    if embeddings.ndim != 2 or embeddings.shape[1] != EMBEDDING_DIM or len(embeddings) == 0:
        raise ValueError(
            f"expected embeddings of shape (n>0, {EMBEDDING_DIM}), got {embeddings.shape}"
        )
    if not np.all(np.isfinite(embeddings)):
        raise ValueError("embeddings must be finite")
