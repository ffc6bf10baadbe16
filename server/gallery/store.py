"""Where the gallery is kept: the store protocols its backends implement, and their shared types.

A store holds identities and their embeddings, durably; it is the truth.
:class:`~.gallery.Gallery` keeps each model's in-memory index in step with it. Two backends,
chosen by URL (:func:`~.gallery.open_store`):

- ``sqlite:///path`` (:mod:`.sqlite`): one file, one server process: a :class:`GalleryStore`.
- ``postgresql://...`` (:mod:`.postgres`): shared by replicas: a :class:`SharedGalleryStore`.
  Every write also appends to a change log, which each replica's gallery follows.

Embedding rows carry an int64 id, the label under which the indexes hold their vector.
"""

from __future__ import annotations

import base64
import binascii
import uuid
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from activeface.errors import ActivefaceError
from activeface.server.errors import ApiError

EMBEDDING_DIM = 128

#: Largest ``list_page`` limit.
MAX_PAGE_LIMIT = 1000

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

    Writes are one transaction each and return the changes they committed (the gallery applies
    them to its indexes; over a :class:`SharedGalleryStore` it follows the log instead, which
    orders them among the other writers'); a write that raises has stored nothing. Reads may run
    in any thread, beside writes.
    """

    #: What the logs call it (no password).
    description: str

    def enroll(
        self, people: Sequence[NewIdentity], model_id: str
    ) -> tuple[list[IdentityRecord], list[Change]]:
        """Create the identities, all or none; DuplicateName when a name key exists already."""
        ...

    def add_embeddings(self, identity_id: str, model_id: str, vectors: Vectors) -> list[Change]:
        """Add embeddings (n, 128) to an identity; IdentityNotFound when there is none."""
        ...

    def delete(self, identity_id: str) -> list[Change]:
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

    def load(self, batch_rows: int) -> tuple[int, Iterator[EmbeddingBatch]]:
        """Every stored embedding, in batches, and the change-log position they reflect (0 for
        a store without a log). The iterator must be drained before the next call."""
        ...

    def close(self) -> None: ...


@runtime_checkable
class SharedGalleryStore(GalleryStore, Protocol):
    """A store that other processes write too, with the change log their galleries follow.

    Only such a store has a log to wait on, so only it has these methods: the type checker keeps
    a gallery from waiting on a store that no one else writes (it tells the two apart once, with
    ``isinstance``).
    """

    def changes_since(self, position: int) -> tuple[int, list[Change]] | None:
        """Changes committed after ``position`` in commit order (a bounded batch: call again
        until the position stops moving) and the position after them; None when the log no
        longer reaches back to ``position`` (pruned): the gallery must reload."""
        ...

    def wait_for_changes(self, timeout_s: float) -> None:
        """Return when another process may have written, or after ``timeout_s`` seconds."""
        ...

    def wake(self) -> None:
        """Make a :meth:`wait_for_changes` in progress return now (the gallery closing)."""
        ...
