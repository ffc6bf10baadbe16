"""The enrolled gallery: SQLite (WAL) on disk, an in-memory embedding matrix for matching.

Every embedding is stored with the id of the model that produced it, and matching only ever
compares embeddings of one model: vectors of different networks live in different spaces.
Writes are single transactions committed with ``synchronous=FULL``, so an enrollment is
all-or-nothing and an acknowledged one survives ``kill -9``. The matrix is rebuilt from the
database at start and updated after each commit, under one lock.

Names are stored in Unicode NFC and are unique under :func:`name_key` (the case-folded NFC
form), so "José" in NFC and in NFD, or "Alice" and "alice", are one name. The key is a column
of its own (``name_key``), added to and filled in for galleries written before it existed.
"""

from __future__ import annotations

import sqlite3
import threading
import unicodedata
import uuid
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from activeface.server.errors import DuplicateName, IdentityNotFound, InvalidName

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

# The scripts whose letters look alike ("a" in Latin and Cyrillic, "o" in all three): a name's
# letters from one of these must not be mixed with letters of any other script.
_CONFUSABLE_SCRIPTS = ("LATIN", "CYRILLIC", "GREEK")


@dataclass(frozen=True)
class IdentityRecord:
    id: str
    name: str
    num_images: int
    created_at: datetime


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


class Gallery:
    """Identities and their embeddings, persisted in a SQLite file."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        # One connection shared by the server's threads; the lock serialises every use.
        self._db = sqlite3.connect(path, check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        self._db.executescript(_SCHEMA)
        self._add_name_keys()
        self._lock = threading.Lock()
        self._vectors: dict[str, NDArray[np.float32]] = {}
        self._owners: dict[str, NDArray[np.str_]] = {}
        self._names: dict[str, str] = {}
        self._load()

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def _add_name_keys(self) -> None:
        """Give every identity its ``name_key``: the column is added to a gallery written before
        it existed, and filled in for rows without one (also rows an older server wrote).

        The index is not UNIQUE: an old gallery may hold names that only differ in case or
        normalisation; they stay as they are, and ``enroll`` refuses any further one.
        """
        self._db.execute("BEGIN IMMEDIATE")
        try:
            columns = {row[1] for row in self._db.execute("PRAGMA table_info(identities)")}
            if "name_key" not in columns:
                self._db.execute("ALTER TABLE identities ADD COLUMN name_key TEXT")
            rows = self._db.execute(
                "SELECT id, name FROM identities WHERE name_key IS NULL"
            ).fetchall()
            self._db.executemany(
                "UPDATE identities SET name_key = ? WHERE id = ?",
                [(name_key(name), id_) for id_, name in rows],
            )
            self._db.execute(
                "CREATE INDEX IF NOT EXISTS identities_by_name_key ON identities(name_key)"
            )
            self._db.execute("COMMIT")
        except BaseException:
            self._db.execute("ROLLBACK")
            raise

    def _load(self) -> None:
        with self._lock:
            self._names = dict(self._db.execute("SELECT id, name FROM identities").fetchall())
            rows = self._db.execute(
                "SELECT model_id, identity_id, vector FROM embeddings ORDER BY id"
            ).fetchall()
            by_model: dict[str, list[tuple[str, bytes]]] = {}
            for model_id, identity_id, blob in rows:
                by_model.setdefault(model_id, []).append((identity_id, blob))
            self._vectors = {}
            self._owners = {}
            for model_id, items in by_model.items():
                self._vectors[model_id] = np.stack(
                    [np.frombuffer(blob, dtype=np.float32) for _, blob in items]
                )
                self._owners[model_id] = np.array([owner for owner, _ in items])

    # -- writes -------------------------------------------------------------------------------

    def enroll(self, name: str, model_id: str, embeddings: NDArray[np.float32]) -> IdentityRecord:
        """Create identity ``name`` with ``embeddings`` (n, 128) in one transaction.

        Raises DuplicateName when an identity has the same :func:`name_key`; the check runs in
        the write transaction (``BEGIN IMMEDIATE`` holds SQLite's write lock), so no other
        writer can slip the same name in between.
        """
        name = validate_name(name)
        key = name_key(name)
        _check_embeddings(embeddings)
        identity_id = uuid.uuid4().hex
        created_at = datetime.now(timezone.utc)
        with self._lock:
            try:
                self._db.execute("BEGIN IMMEDIATE")
                existing = self._db.execute(
                    "SELECT name FROM identities WHERE name_key = ? LIMIT 1", (key,)
                ).fetchone()
                if existing is not None:
                    raise DuplicateName(
                        f"an identity named {existing[0]!r} exists already (names are compared "
                        "in Unicode NFC, ignoring case)"
                    )
                self._db.execute(
                    "INSERT INTO identities (id, name, name_key, created_at) VALUES (?, ?, ?, ?)",
                    (identity_id, name, key, created_at.isoformat()),
                )
                self._insert_embeddings(identity_id, model_id, embeddings, created_at)
                self._db.execute("COMMIT")
            except sqlite3.IntegrityError:
                self._db.execute("ROLLBACK")
                raise DuplicateName(f"an identity named {name!r} exists already") from None
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._names[identity_id] = name
            self._append(model_id, identity_id, embeddings)
        return IdentityRecord(identity_id, name, len(embeddings), created_at)

    def add_images(
        self, identity_id: str, model_id: str, embeddings: NDArray[np.float32]
    ) -> IdentityRecord:
        """Add ``embeddings`` (n, 128) to an existing identity in one transaction."""
        _check_embeddings(embeddings)
        created_at = datetime.now(timezone.utc)
        with self._lock:
            if identity_id not in self._names:
                raise IdentityNotFound(f"no identity with id {identity_id!r}")
            try:
                self._db.execute("BEGIN IMMEDIATE")
                self._insert_embeddings(identity_id, model_id, embeddings, created_at)
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._append(model_id, identity_id, embeddings)
        return self.get(identity_id)

    def delete(self, identity_id: str) -> None:
        with self._lock:
            cursor = self._db.execute("DELETE FROM identities WHERE id = ?", (identity_id,))
            if cursor.rowcount == 0:
                raise IdentityNotFound(f"no identity with id {identity_id!r}")
            del self._names[identity_id]
            for model_id in list(self._vectors):
                keep = self._owners[model_id] != identity_id
                self._vectors[model_id] = self._vectors[model_id][keep]
                self._owners[model_id] = self._owners[model_id][keep]

    def _insert_embeddings(
        self,
        identity_id: str,
        model_id: str,
        embeddings: NDArray[np.float32],
        created_at: datetime,
    ) -> None:
        self._db.executemany(
            "INSERT INTO embeddings (identity_id, model_id, vector, created_at)"
            " VALUES (?, ?, ?, ?)",
            [
                (identity_id, model_id, vector.astype(np.float32).tobytes(), created_at.isoformat())
                for vector in embeddings
            ],
        )

    def _append(self, model_id: str, identity_id: str, embeddings: NDArray[np.float32]) -> None:
        rows = embeddings.astype(np.float32)
        owners = np.array([identity_id] * len(rows))
        if model_id in self._vectors:
            self._vectors[model_id] = np.concatenate([self._vectors[model_id], rows])
            self._owners[model_id] = np.concatenate([self._owners[model_id], owners])
        else:
            self._vectors[model_id] = rows
            self._owners[model_id] = owners

    # -- reads --------------------------------------------------------------------------------

    def list(self) -> list[IdentityRecord]:
        with self._lock:
            rows = self._db.execute(
                "SELECT i.id, i.name, i.created_at, COUNT(e.id) FROM identities i"
                " LEFT JOIN embeddings e ON e.identity_id = i.id"
                " GROUP BY i.id ORDER BY i.created_at, i.name"
            ).fetchall()
        return [
            IdentityRecord(id_, name, count, datetime.fromisoformat(created))
            for id_, name, created, count in rows
        ]

    def get(self, identity_id: str) -> IdentityRecord:
        for record in self.list():
            if record.id == identity_id:
                return record
        raise IdentityNotFound(f"no identity with id {identity_id!r}")

    def count(self) -> int:
        with self._lock:
            return len(self._names)

    def embedding_count(self) -> int:
        with self._lock:
            return sum(len(v) for v in self._vectors.values())

    def match(self, embedding: NDArray[np.float32], model_id: str) -> Match | None:
        """Nearest identity among embeddings of ``model_id`` (eq. 2); None if there are none.

        An identity's distance is its closest enrolled embedding.
        """
        with self._lock:
            vectors = self._vectors.get(model_id)
            if vectors is None or len(vectors) == 0:
                return None
            owners = self._owners[model_id]
            distances = np.linalg.norm(vectors - embedding[None, :], axis=1)
            order = np.argsort(distances, kind="stable")
            best_owner = str(owners[order[0]])
            runner_up: tuple[str, float] | None = None
            for index in order[1:]:
                if owners[index] != best_owner:
                    runner_up = (self._names[str(owners[index])], float(distances[index]))
                    break
            return Match(
                identity_id=best_owner,
                name=self._names[best_owner],
                distance=float(distances[order[0]]),
                runner_up_name=runner_up[0] if runner_up else None,
                runner_up_distance=runner_up[1] if runner_up else None,
            )


def _check_embeddings(embeddings: NDArray[np.float32]) -> None:
    if embeddings.ndim != 2 or embeddings.shape[1] != EMBEDDING_DIM or len(embeddings) == 0:
        raise ValueError(
            f"expected embeddings of shape (n>0, {EMBEDDING_DIM}), got {embeddings.shape}"
        )
    if not np.all(np.isfinite(embeddings)):
        raise ValueError("embeddings must be finite")
