"""The embedded gallery store: one SQLite file (WAL), written by one server process.

Writes are single transactions (``BEGIN IMMEDIATE`` takes SQLite's write lock, so the duplicate
check and the insert see one state) committed with ``synchronous=FULL``: an enrolment is
all-or-nothing and an acknowledged one survives ``kill -9``. Writes are serialised by one
connection and a lock; reads go through one connection per thread (WAL readers never wait on
the writer).

Lookups by id use the primary keys; ``count`` reads a total kept by triggers in the same
transaction as the rows (``totals``), not a scan; ``list_after`` pages by the key
``(created_at, id)`` (an index), so a page costs O(log n + limit).

The change log (``gallery_changes``: position, model, embedding id, added?, time) is kept by
triggers on ``embeddings``, in the transaction of the rows (cascaded deletes fire them too), so
any writer of the file keeps it once a server of this version has created it; the gallery reads
each write back from it, and a saved index catches up from it at start (docs/gallery.md).
Rows older than :data:`~.store.CHANGE_LOG_RETENTION` are pruned at open, ``gallery_state``
notes how far, and holds the gallery's id.

The name key is a column of its own (``name_key``), added to and filled in for galleries
written before it existed. Its index is not UNIQUE: an old gallery may hold names that only
differ in case or normalisation; they stay as they are, and ``enroll`` refuses any further one.

The file is private: made 0600 (its folder 0700 where this makes it) before SQLite opens it, so
that the WAL and shared-memory files SQLite makes beside it take its mode too; an older
gallery's 0644 files are made private on open. Embeddings are biometric data.
"""

from __future__ import annotations

import contextlib
import os
import sqlite3
import stat
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from activeface.private import create_private_file, make_private, private_dir
from activeface.server.errors import DuplicateName, IdentityNotFound
from activeface.server.gallery.store import (
    CHANGE_LOG_RETENTION,
    CHANGES_PER_READ,
    Change,
    EmbeddingBatch,
    GalleryUnavailable,
    IdentityRecord,
    NewIdentity,
    PageKey,
    StoredIdentity,
    Vectors,
    batches_by_model,
    changes_from_log,
    new_identity_id,
)
from activeface.server.names import name_key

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

#: The change log and the gallery's state (its id, how far the log was pruned), kept like the
#: totals. The position is the log's AUTOINCREMENT counter (sqlite_sequence): never reused,
#: also after a prune.
_LOG = """
CREATE TABLE IF NOT EXISTS gallery_changes (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    model_id TEXT NOT NULL,
    embedding_id INTEGER NOT NULL,
    added INTEGER NOT NULL,
    changed_at INTEGER NOT NULL DEFAULT (CAST(strftime('%s', 'now') AS INTEGER))
);
CREATE TABLE IF NOT EXISTS gallery_state (
    one INTEGER PRIMARY KEY CHECK (one = 1),
    gallery_id TEXT NOT NULL,
    pruned_through INTEGER NOT NULL
);
INSERT OR IGNORE INTO gallery_state VALUES (1, lower(hex(randomblob(16))), 0);
CREATE TRIGGER IF NOT EXISTS embeddings_logged_added AFTER INSERT ON embeddings
    BEGIN INSERT INTO gallery_changes (model_id, embedding_id, added)
    VALUES (new.model_id, new.id, 1); END;
CREATE TRIGGER IF NOT EXISTS embeddings_logged_removed AFTER DELETE ON embeddings
    BEGIN INSERT INTO gallery_changes (model_id, embedding_id, added)
    VALUES (old.model_id, old.id, 0); END;
"""

_POSITION = "SELECT coalesce((SELECT seq FROM sqlite_sequence WHERE name = 'gallery_changes'), 0)"

IDENTITY_COLUMNS = (
    "i.id, i.name, i.created_at, (SELECT COUNT(*) FROM embeddings e WHERE e.identity_id = i.id)"
)


def _refuse_unusable(path: Path, create: bool) -> None:
    """GalleryUnavailable, before SQLite touches anything, for a path that is no gallery file:
    a folder, a device, or (``create`` False) nothing at all."""
    try:
        found = path.stat()
    except FileNotFoundError:
        if not create:
            raise GalleryUnavailable(f"there is no SQLite gallery at {path}") from None
        return
    except OSError as error:
        raise GalleryUnavailable(
            f"cannot open the SQLite gallery {path}: {error.strerror}"
        ) from None
    if stat.S_ISDIR(found.st_mode):
        raise GalleryUnavailable(f"the SQLite gallery {path} is a directory, not a file")
    if not stat.S_ISREG(found.st_mode):
        raise GalleryUnavailable(f"the SQLite gallery {path} is not a regular file (a device?)")


def _create_private(path: Path) -> None:
    """``path`` as an empty 0600 file if there is none (SQLite takes an empty file for a new
    database, and gives its WAL and SHM files its mode), its folders 0700 where made here."""
    private_dir(path.parent)
    with contextlib.suppress(FileExistsError):  # an existing gallery, or made meanwhile
        os.close(create_private_file(path))


class SqliteStore:
    """The gallery in the SQLite file at ``path`` (see the module docstring), created when
    there is none unless ``create`` is False. GalleryUnavailable, one line, for a path that is
    no gallery: a folder, a device, a file that is not a SQLite database, or (``create``
    False) a missing file or a SQLite database without a gallery in it; nothing is written to
    such a path."""

    def __init__(self, path: Path, *, create: bool = True) -> None:
        self.path = path
        self.description = f"sqlite:///{path}"
        _refuse_unusable(path, create)
        try:
            if create:
                _create_private(path)
            # The writer connection, used under the writer lock only.
            self._db = self._connect()
            try:
                if not create and not self._holds_gallery():
                    raise GalleryUnavailable(
                        f"{path} is a SQLite database without an activeface gallery in it"
                    )
                self._db.execute("PRAGMA journal_mode=WAL")  # the first read: a database?
                if create:  # a gallery an older version wrote 0644, and its WAL and SHM
                    for each in (path, Path(f"{path}-wal"), Path(f"{path}-shm")):
                        make_private(each)
                self._db.execute("PRAGMA synchronous=FULL")
                self._db.execute("PRAGMA foreign_keys=ON")
                self._db.executescript(_SCHEMA)
                self._lock = threading.Lock()
                self._local = threading.local()
                self._migrate()
                self._prune()
                self.gallery_id: str = self._db.execute(
                    "SELECT gallery_id FROM gallery_state"
                ).fetchone()[0]
            except BaseException:
                self._db.close()
                raise
        except sqlite3.DatabaseError as error:  # "file is not a database", a read-only file
            raise GalleryUnavailable(f"cannot open the SQLite gallery {path}: {error}") from None
        except OSError as error:
            raise GalleryUnavailable(
                f"cannot create the SQLite gallery {path}: {error.strerror}"
            ) from None

    def _holds_gallery(self) -> bool:
        """Whether the database has the gallery's tables (a read: nothing is written)."""
        found = self._db.execute(
            "SELECT count(*) FROM sqlite_master WHERE type = 'table' AND name IN"
            " ('identities', 'embeddings')"
        ).fetchone()
        return bool(found[0] == 2)

    def _connect(self) -> sqlite3.Connection:
        return sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)

    def close(self) -> None:
        """Close the writer; let the readers go. A reader is not closed here: another thread
        may be in the middle of a query on it (the model loader's count at shut-down did
        that), and closing a connection under a running query crashes the process. Each is
        closed when the last reference to it goes: its thread's, once the query is done."""
        with self._lock:
            self._local = threading.local()
            self._db.close()

    def _reader(self) -> sqlite3.Connection:
        """This thread's read connection (opened on first use)."""
        reader: sqlite3.Connection | None = getattr(self._local, "db", None)
        if reader is None:
            reader = self._connect()
            reader.execute("PRAGMA query_only=ON")
            self._local.db = reader
        return reader

    @contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        """``BEGIN IMMEDIATE`` ... ``COMMIT`` on the writer connection (ROLLBACK on any error),
        under the writer lock."""
        with self._lock:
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
        create the totals, their triggers and the paging index."""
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
            for statement in (_TOTALS + _LOG).split(";\n"):
                if statement.strip():
                    db.execute(statement)

    def _prune(self) -> None:
        """Delete log rows older than :data:`CHANGE_LOG_RETENTION`, noting how far."""
        oldest_kept_s = int(
            datetime.now(timezone.utc).timestamp() - CHANGE_LOG_RETENTION.total_seconds()
        )
        with self._transaction() as db:
            (through,) = db.execute(
                "SELECT max(seq) FROM gallery_changes WHERE changed_at < ?", (oldest_kept_s,)
            ).fetchone()
            if through is not None:
                db.execute("DELETE FROM gallery_changes WHERE seq <= ?", (through,))
                db.execute(
                    "UPDATE gallery_state SET pruned_through = max(pruned_through, ?)", (through,)
                )

    # -- writes -------------------------------------------------------------------------------

    def enroll(self, people: Sequence[NewIdentity], model_id: str) -> list[IdentityRecord]:
        created_at = datetime.now(timezone.utc)
        records: list[IdentityRecord] = []
        try:
            with self._transaction() as db:
                for person in people:
                    _refuse_duplicate(db, person.key)
                    identity_id = new_identity_id()
                    db.execute(
                        "INSERT INTO identities (id, name, name_key, created_at)"
                        " VALUES (?, ?, ?, ?)",
                        (identity_id, person.name, person.key, created_at.isoformat()),
                    )
                    _insert_embeddings(db, identity_id, model_id, person.embeddings, created_at)
                    records.append(
                        IdentityRecord(identity_id, person.name, len(person.embeddings), created_at)
                    )
        except sqlite3.IntegrityError:  # the UNIQUE name, where name_key did not catch it
            which = repr(people[0].name) if len(people) == 1 else "one of these names"
            raise DuplicateName(f"an identity named {which} exists already") from None
        return records

    def add_embeddings(self, identity_id: str, model_id: str, vectors: Vectors) -> None:
        created_at = datetime.now(timezone.utc)
        with self._transaction() as db:
            if (
                db.execute("SELECT 1 FROM identities WHERE id = ?", (identity_id,)).fetchone()
                is None
            ):
                raise IdentityNotFound(f"no identity with id {identity_id!r}")
            _insert_embeddings(db, identity_id, model_id, vectors, created_at)

    def delete(self, identity_id: str) -> None:
        with self._transaction() as db:
            if db.execute("DELETE FROM identities WHERE id = ?", (identity_id,)).rowcount == 0:
                raise IdentityNotFound(f"no identity with id {identity_id!r}")

    def restore(self, identities: Sequence[StoredIdentity]) -> None:
        try:
            with self._transaction() as db:
                for identity in identities:
                    record = identity.record
                    db.execute(
                        "INSERT INTO identities (id, name, name_key, created_at)"
                        " VALUES (?, ?, ?, ?)",
                        (record.id, record.name, name_key(record.name),
                         record.created_at.isoformat()),
                    )  # fmt: skip
                    db.executemany(
                        "INSERT INTO embeddings (identity_id, model_id, vector, created_at)"
                        " VALUES (?, ?, ?, ?)",
                        [
                            (record.id, model_id, vector, record.created_at.isoformat())
                            for model_id, vector in identity.embeddings
                        ],
                    )
        except sqlite3.IntegrityError as error:
            raise DuplicateName(f"the target gallery holds one of these already: {error}") from None

    # -- reads --------------------------------------------------------------------------------

    def get(self, identity_id: str) -> IdentityRecord:
        row = (
            self._reader()
            .execute(f"SELECT {IDENTITY_COLUMNS} FROM identities i WHERE i.id = ?", (identity_id,))
            .fetchone()
        )
        if row is None:
            raise IdentityNotFound(f"no identity with id {identity_id!r}")
        return _record(row)

    def list_all(self) -> list[IdentityRecord]:
        rows = self._reader().execute(
            f"SELECT {IDENTITY_COLUMNS} FROM identities i ORDER BY i.created_at, i.name"
        )
        return [_record(row) for row in rows]

    def list_after(self, after: PageKey | None, limit: int) -> list[IdentityRecord]:
        query = (
            f"SELECT {IDENTITY_COLUMNS} FROM identities i WHERE (i.created_at, i.id) > (?, ?)"
            " ORDER BY i.created_at, i.id LIMIT ?"
        )
        rows = self._reader().execute(query, (*(after or ("", "")), limit))
        return [_record(row) for row in rows]

    def count(self) -> int:
        return self._total("identities")

    def embedding_count(self) -> int:
        return self._total("embeddings")

    def _total(self, name: str) -> int:
        row = self._reader().execute("SELECT value FROM totals WHERE name = ?", (name,)).fetchone()
        return int(row[0])

    def embeddings_of(self, identity_ids: Sequence[str]) -> dict[str, list[tuple[str, bytes]]]:
        found: dict[str, list[tuple[str, bytes]]] = {
            identity_id: [] for identity_id in identity_ids
        }
        for start in range(0, len(identity_ids), 500):  # SQLite's bound-parameter limit
            part = list(identity_ids[start : start + 500])
            rows = self._reader().execute(
                "SELECT identity_id, model_id, vector FROM embeddings"
                f" WHERE identity_id IN ({','.join('?' * len(part))}) ORDER BY id",
                part,
            )
            for identity_id, model_id, vector in rows:
                found[identity_id].append((model_id, bytes(vector)))
        return found

    def owners(self, labels: Sequence[int]) -> dict[int, tuple[str, str]]:
        owners: dict[int, tuple[str, str]] = {}
        # In slices: older SQLite builds allow at most 999 parameters in a statement.
        for start in range(0, len(labels), 500):
            part = list(labels[start : start + 500])
            rows = self._reader().execute(
                "SELECT e.id, i.id, i.name FROM embeddings e JOIN identities i"
                f" ON i.id = e.identity_id WHERE e.id IN ({','.join('?' * len(part))})",
                part,
            )
            owners.update((label, (identity_id, name)) for label, identity_id, name in rows)
        return owners

    def load(
        self, batch_rows: int, skip_models: Sequence[str] = ()
    ) -> tuple[int, Iterator[EmbeddingBatch]]:
        # One read transaction on a connection of its own (WAL: a snapshot): the embeddings and
        # the log position agree.
        conn = self._connect()
        conn.execute("BEGIN")
        (position,) = conn.execute(_POSITION).fetchone()
        return int(position), self._batches(conn, batch_rows, skip_models)

    @staticmethod
    def _batches(
        conn: sqlite3.Connection, batch_rows: int, skip_models: Sequence[str]
    ) -> Iterator[EmbeddingBatch]:
        try:
            rows = conn.execute(
                "SELECT model_id, id, vector FROM embeddings"
                f" WHERE model_id NOT IN ({','.join('?' * len(skip_models))}) ORDER BY id",
                list(skip_models),
            )
            while batch := rows.fetchmany(batch_rows):
                yield from batches_by_model(batch)
        finally:
            conn.close()

    def changes_since(self, position: int) -> tuple[int, list[Change]] | None:
        # On the writer connection, under its lock: the prune mark and the log rows agree (this
        # process is the file's one writer), and no reader connection outlives close().
        with self._lock:
            (pruned_through,) = self._db.execute(
                "SELECT pruned_through FROM gallery_state"
            ).fetchone()
            rows = self._db.execute(
                "SELECT l.seq, l.model_id, l.added, l.embedding_id, e.vector"
                " FROM gallery_changes l LEFT JOIN embeddings e"
                " ON l.added AND e.id = l.embedding_id"
                " WHERE l.seq > ? ORDER BY l.seq LIMIT ?",
                (position, CHANGES_PER_READ),
            ).fetchall()
        if pruned_through > position:
            return None
        if not rows:
            return position, []
        return int(rows[-1][0]), changes_from_log(
            [
                (seq, model_id, bool(added), label, vector)
                for seq, model_id, added, label, vector in rows
            ]
        )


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
    embeddings: Vectors,
    created_at: datetime,
) -> None:
    """Insert the rows (their row ids are the index labels; the log trigger records them)."""
    db.executemany(
        "INSERT INTO embeddings (identity_id, model_id, vector, created_at) VALUES (?, ?, ?, ?)",
        [
            (identity_id, model_id, vector.astype(np.float32).tobytes(), created_at.isoformat())
            for vector in embeddings
        ],
    )


def _record(row: tuple[str, str, str, int]) -> IdentityRecord:
    id_, name, created, count = row
    return IdentityRecord(id_, name, count, datetime.fromisoformat(created))
