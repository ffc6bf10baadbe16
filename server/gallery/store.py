"""Where the gallery is kept: the store protocols its backends implement, and their shared types.

A store holds identities and their embeddings, durably; it is the truth.
:class:`~.gallery.Gallery` keeps each model's in-memory index in step with it. Two backends,
chosen by URL (:func:`~.gallery.open_store`):

- ``sqlite:///path`` (:mod:`.sqlite`): one file, one server process: a :class:`GalleryStore`.
- ``postgresql://...`` (:mod:`.postgres`): shared by replicas: a :class:`SharedGalleryStore`.

Every write also appends to the store's change log (one row per embedding added or removed, in
the write's transaction), which the gallery follows: after each of its own writes, for what
other replicas commit (PostgreSQL), and at start from a saved index's position
(:mod:`.saved`). Each store has a ``gallery_id`` (random, made with the store) that tells a saved
index of this gallery from one of another store that happens to be at the same position.

Embedding rows carry an int64 id, the label under which the indexes hold their vector.
"""

from __future__ import annotations

import base64
import binascii
import uuid
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from activeface.errors import ActivefaceError
from activeface.server.errors import ApiError

EMBEDDING_DIM = 128

#: Largest ``list_page`` limit.
MAX_PAGE_LIMIT = 1000

#: Change-log rows older than this are pruned when a store is opened.
CHANGE_LOG_RETENTION = timedelta(days=7)

#: Change-log rows one ``changes_since`` call returns at most.
CHANGES_PER_READ = 10_000

Labels = NDArray[np.int64]
Vectors = NDArray[np.float32]


@dataclass(frozen=True)
class IdentityRecord:
    id: str
    name: str
    num_images: int
    created_at: datetime


@dataclass(frozen=True)
class NewIdentity:
    """An identity to create: its checked name (NFC), its name key and embeddings (n, 128)."""

    name: str
    key: str
    embeddings: Vectors


@dataclass(frozen=True)
class StoredIdentity:
    """An identity with everything a store holds of it, for copying between stores:
    ``embeddings`` as (model id, 512-byte float32 vector), in the order they were added."""

    record: IdentityRecord
    embeddings: tuple[tuple[str, bytes], ...]


@dataclass(frozen=True)
class Change:
    """Committed embeddings of one model: added (``vectors`` (n, 128) under ``labels`` (n,)) or
    removed (``vectors`` None)."""

    model_id: str
    labels: Labels
    vectors: Vectors | None


@dataclass(frozen=True)
class EmbeddingBatch:
    """Stored embeddings of one model: ``vectors`` (n, 128) under ``labels`` (n,)."""

    model_id: str
    labels: Labels
    vectors: Vectors


def new_identity_id() -> str:
    """A new identity's id: 32 hex digits, random (no order, nothing to guess from)."""
    return uuid.uuid4().hex


def removals(owned: Sequence[tuple[str, int]]) -> list[Change]:
    """(model id, label) rows of deleted embeddings as one removal per model."""
    by_model: dict[str, list[int]] = {}
    for model_id, label in owned:
        by_model.setdefault(model_id, []).append(label)
    return [
        Change(model_id, np.array(labels, np.int64), None) for model_id, labels in by_model.items()
    ]


def batches_by_model(rows: Sequence[tuple[str, int, bytes]]) -> Iterator[EmbeddingBatch]:
    """(model_id, label, 512-byte float32 vector) rows as one batch per model, in row order.

    Arrays at once: a million 512-byte blobs held as Python objects would leave the allocator's
    arenas behind.
    """
    by_model: dict[str, list[tuple[str, int, bytes]]] = {}
    for row in rows:
        by_model.setdefault(row[0], []).append(row)
    for model_id, model_rows in by_model.items():
        labels = np.array([label for _, label, _ in model_rows], np.int64)
        blob = b"".join(vector for _, _, vector in model_rows)
        vectors = np.frombuffer(blob, np.float32).reshape(-1, EMBEDDING_DIM)
        yield EmbeddingBatch(model_id, labels, vectors)


LogRow = tuple[int, str, bool, int, bytes | None]
"""A change-log row joined to its embedding: (position, model id, added?, embedding id, the
512-byte vector of an addition whose row still exists, else None)."""


def changes_from_log(rows: Sequence[LogRow]) -> list[Change]:
    """Log rows (position order) as changes: runs of one model and one kind; an addition whose
    row is gone (deleted since: its removal follows in the log) is left out."""
    changes: list[Change] = []
    run: list[tuple[int, bytes | None]] = []
    for number, (_, model_id, added, label, vector) in enumerate(rows):
        if not (added and vector is None):
            run.append((label, vector))
        following = rows[number + 1] if number + 1 < len(rows) else None
        if following is None or (following[1], following[2]) != (model_id, added):
            if run:
                labels = np.array([label for label, _ in run], np.int64)
                vectors = (
                    np.frombuffer(b"".join(v for _, v in run if v is not None), np.float32).reshape(
                        len(run), -1
                    )
                    if added
                    else None
                )
                changes.append(Change(model_id, labels, vectors))
            run = []
    return changes


PageKey = tuple[str, str]
"""Where a page starts: after the identity with this (created_at ISO 8601, id)."""


class GalleryUnavailable(ActivefaceError, RuntimeError):
    """The gallery cannot be opened: a bad URL, an unreachable or refusing database, or a
    schema this version does not know. Its message is one line, without a password, which a
    command prints as it is (activeface.errors)."""


class GalleryNotEmpty(ActivefaceError):
    """A gallery that a command fills holds identities already (the copy's target, the gallery
    benchmark's database); nothing was written to it."""


class StoreUnavailable(ApiError, ActivefaceError):
    """The gallery's database cannot be reached now (503): the request may be retried. Over
    HTTP the ApiError handler answers it (the app has none for ActivefaceError); a command
    that loses its database midway reports it in one line."""

    status_code = 503
    code = "gallery_unavailable"


class InvalidCursor(ApiError):
    """A ``list_page`` cursor this gallery did not hand out (400)."""

    code = "invalid_cursor"


def encode_cursor(created_at: datetime, identity_id: str) -> str:
    """The opaque cursor of the page after this identity (URL-safe base64)."""
    return base64.urlsafe_b64encode(f"{created_at.isoformat()}\n{identity_id}".encode()).decode()


def decode_cursor(cursor: str) -> PageKey:
    """The page key of a cursor of :func:`encode_cursor`; InvalidCursor for anything else."""
    try:
        created_at, identity_id = base64.urlsafe_b64decode(cursor.encode()).decode().split("\n")
        datetime.fromisoformat(created_at)
    except (binascii.Error, UnicodeError, ValueError):
        raise InvalidCursor(f"not a cursor of this listing: {cursor[:64]!r}") from None
    return created_at, identity_id


class GalleryStore(Protocol):
    """Durable identities and embeddings (see the module docstring).

    Writes are one transaction each and append what they change to the change log, which the
    gallery reads back (:meth:`changes_since`) into its indexes, in commit order; a write that
    raises has stored nothing. Reads may run in any thread, beside writes.
    """

    #: What the logs call it (no password).
    description: str
    #: This store's id (32 hex digits, made with the store, never changed).
    gallery_id: str

    def enroll(self, people: Sequence[NewIdentity], model_id: str) -> list[IdentityRecord]:
        """Create the identities, all or none; DuplicateName when a name key exists already."""
        ...

    def add_embeddings(self, identity_id: str, model_id: str, vectors: Vectors) -> None:
        """Add embeddings (n, 128) to an identity; IdentityNotFound when there is none."""
        ...

    def delete(self, identity_id: str) -> None:
        """Delete the identity and its embeddings; IdentityNotFound when there is none."""
        ...

    def restore(self, identities: Sequence[StoredIdentity]) -> None:
        """Insert identities copied from another store (ids, names and times kept), in one
        transaction; DuplicateName when an id or name key exists already."""
        ...

    def get(self, identity_id: str) -> IdentityRecord:
        """By primary key; IdentityNotFound when there is none."""
        ...

    def list_all(self) -> list[IdentityRecord]:
        """Every identity, ordered by (created_at, name)."""
        ...

    def list_after(self, after: PageKey | None, limit: int) -> list[IdentityRecord]:
        """Up to ``limit`` identities after ``after`` in (created_at, id) order (keyset)."""
        ...

    def count(self) -> int:
        """Identities stored (a kept total, not a scan)."""
        ...

    def embedding_count(self) -> int:
        """Embeddings stored, all models (a kept total, not a scan)."""
        ...

    def embeddings_of(self, identity_ids: Sequence[str]) -> dict[str, list[tuple[str, bytes]]]:
        """Each identity's (model id, 512-byte vector) rows in the order they were added."""
        ...

    def owners(self, labels: Sequence[int]) -> dict[int, tuple[str, str]]:
        """(identity id, name) of each label still stored; deleted ones are absent."""
        ...

    def load(
        self, batch_rows: int, skip_models: Sequence[str] = ()
    ) -> tuple[int, Iterator[EmbeddingBatch]]:
        """Every stored embedding, in batches, but those of ``skip_models``; and the change-log
        position they reflect. The iterator must be drained before the next call."""
        ...

    def changes_since(self, position: int) -> tuple[int, list[Change]] | None:
        """Changes committed after ``position`` in commit order (a bounded batch: call again
        until the position stops moving) and the position after them; None when the log no
        longer reaches back to ``position`` (pruned): the gallery must reload."""
        ...

    def close(self) -> None: ...


@runtime_checkable
class SharedGalleryStore(GalleryStore, Protocol):
    """A store that other processes write too: its galleries also wait on its change log.

    Only such a store has a log to wait on, so only it has these methods: the type checker keeps
    a gallery from waiting on a store that no one else writes (it tells the two apart once, with
    ``isinstance``).
    """

    def wait_for_changes(self, timeout_s: float) -> None:
        """Return when another process may have written, or after ``timeout_s`` seconds."""
        ...

    def wake(self) -> None:
        """Make a :meth:`wait_for_changes` in progress return now (the gallery closing)."""
        ...
