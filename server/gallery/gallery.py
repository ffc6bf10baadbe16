"""The enrolled gallery: a durable store (SQLite or PostgreSQL) and in-memory embedding indexes.

Every embedding is stored with the id of the model that produced it, and matching only ever
compares embeddings of one model: vectors of different networks live in different spaces.

The store (:mod:`.store`) is the truth; each model's index (:mod:`.index`: exact up to
``exact_max_embeddings`` vectors, HNSW above) is built from it at start, or loaded from the
gallery's saved HNSW indexes (:mod:`.saved`, with ``index_dir``), and kept in step after by
following the store's change log: each write catches up before it returns, and with
PostgreSQL (every replica writes) a follower thread applies what the others committed within
milliseconds of their commit. Index updates are serialised by one lock, in commit order.

With ``index_dir``, the HNSW indexes are saved there in the background (:meth:`Gallery.save_index`:
after a build, then every :data:`SAVE_AFTER_CHANGES` log positions or :data:`SAVE_AFTER_S` with
any change, and at :meth:`Gallery.close`), and loaded at start: a saved index is caught up from
the log past its position; one that does not match is refused (one log line) and the indexes
are built from the store.

Reads take no gallery lock: the store reads through connections of their own and the index's
search is lock-free. A match resolves the index's labels (embedding ids) to identities in the
store, so an identity deleted (committed) is never returned, even by a replica whose index has
not yet heard of the deletion.

``list_page`` pages by the key ``(created_at, id)`` (an index of both stores), so a page costs
O(log n + limit) and concurrent writes neither repeat nor skip an identity that exists for the
whole paging; ``count`` reads a total the store keeps, not a scan.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal
from urllib.parse import unquote

import numpy as np
from numpy.typing import NDArray

from activeface.server.gallery.index import (
    NO_LABEL,
    EmbeddingIndex,
    ExactIndex,
    HnswIndex,
    IndexKind,
    ProgressCallback,
)
from activeface.server.gallery.saved import LoadedIndex, SavedIndexes, SavedIndexRefused
from activeface.server.gallery.store import (
    EMBEDDING_DIM,
    MAX_PAGE_LIMIT,
    Change,
    EmbeddingBatch,
    GalleryStore,
    GalleryUnavailable,
    IdentityRecord,
    NewIdentity,
    SharedGalleryStore,
    decode_cursor,
    encode_cursor,
)
from activeface.server.names import name_key, validate_name

log = logging.getLogger(__name__)

#: Up to this many embeddings of one model, the exact index; above, HNSW (``index="auto"``).
#: Measured in docs/gallery.md.
EXACT_MAX_EMBEDDINGS = 50_000

#: Embeddings a match asks the index for first; more (x4 each time) while they all belong to
#: one identity, until a runner-up is found or the index has no more.
MATCH_CANDIDATES = 8

#: Rows read per batch while the indexes are rebuilt.
_LOAD_BATCH = 16_384

#: A shared store's follower checks the log at least this often, notified or not (a lost
#: notification costs at most this much delay).
FOLLOW_POLL_S = 0.5

#: After a failure to follow the log (the database unreachable), the follower waits this long
#: before it tries again, doubling up to :data:`FOLLOW_BACKOFF_MAX_S`.
FOLLOW_BACKOFF_S = 0.2
FOLLOW_BACKOFF_MAX_S = 5.0

#: Saved indexes (``index_dir``): a save is due this many log positions (embeddings added or
#: removed) after the last one, or :data:`SAVE_AFTER_S` after it with any change at all; the
#: saver checks every :data:`SAVE_CHECK_S`. A restart catches up at most ~that many changes
#: (10,000 HNSW additions: ~5 s on 2 cores) more than the clean shutdown's save leaves.
SAVE_AFTER_CHANGES = 10_000
SAVE_AFTER_S = 600.0
SAVE_CHECK_S = 30.0

IndexChoice = Literal["auto", "exact", "hnsw"]


@dataclass(frozen=True)
class Match:
    """Nearest identity and runner-up (nearest other identity) for one query embedding."""

    identity_id: str
    name: str
    distance: float
    runner_up_name: str | None
    runner_up_distance: float | None


_Page = tuple[list[IdentityRecord], str | None]
"""A page of identities and the next page's cursor (``Gallery.list`` shadows ``list`` there)."""

_Ranked = list[tuple[str, str, float]]
"""(identity id, name, distance) rows, nearest first."""


def open_store(url: str, *, pool_size: int = 8, create: bool = True) -> GalleryStore:
    """The store a gallery URL names: ``sqlite:///`` followed by the file's path (as
    SQLAlchemy writes it: ``sqlite:////var/lib/g.sqlite3`` is absolute, ``sqlite:///g.sqlite3``
    relative to the working directory), or ``postgresql://...`` (``postgres://`` too).
    GalleryUnavailable for any other, or for a store that cannot be opened; with ``create``
    False also for a SQLite file that does not exist or a database without a gallery (nothing
    is created)."""
    scheme = url.split(":", 1)[0].lower()
    if scheme == "sqlite":
        path = url.removeprefix("sqlite:///")
        if path == url or not path:
            raise GalleryUnavailable(f"a SQLite gallery URL is sqlite:///PATH, not {url!r}")
        from activeface.server.gallery.sqlite import SqliteStore

        return SqliteStore(Path(unquote(path)), create=create)
    if scheme in ("postgresql", "postgres"):
        from activeface.server.gallery.postgres import PostgresStore

        return PostgresStore(url, pool_size=pool_size, create=create)
    raise GalleryUnavailable(
        f"the gallery URL must start with sqlite:/// or postgresql://, not {scheme!r}"
    )


def open_gallery(
    url: str,
    *,
    index: IndexChoice = "auto",
    pool_size: int = 8,
    progress: ProgressCallback | None = None,
    data_dir: Path | None = None,
) -> Gallery:
    """The gallery of ``url`` (:func:`open_store`), its indexes loaded or built. Its HNSW
    indexes are saved beside a SQLite store, and in ``data_dir`` for a PostgreSQL one (None:
    not saved)."""
    from activeface.server.gallery.sqlite import SqliteStore

    store = open_store(url, pool_size=pool_size)
    index_dir = store.path.parent if isinstance(store, SqliteStore) else data_dir
    return Gallery(store, index=index, progress=progress, index_dir=index_dir)


class Gallery:
    """Identities and their embeddings: a store and one index per model (see the module
    docstring).

    ``index``: "auto" (exact up to ``exact_max_embeddings`` embeddings of a model, HNSW above),
    or always "exact" or "hnsw". ``progress(done, total)`` is called while a large index builds.
    ``index_dir``: where the HNSW indexes are saved and loaded from (module docstring; not with
    ``index="exact"``); None: built from the store at every start.
    """

    def __init__(
        self,
        store: GalleryStore,
        *,
        index: IndexChoice = "auto",
        exact_max_embeddings: int = EXACT_MAX_EMBEDDINGS,
        progress: ProgressCallback | None = None,
        index_dir: Path | None = None,
    ) -> None:
        self.store = store
        #: The store again when other processes write it too (PostgreSQL): the follower thread
        #: waits on its change log.
        self._shared = store if isinstance(store, SharedGalleryStore) else None
        self._index_choice = index
        self._exact_max = exact_max_embeddings
        self._lock = threading.Lock()  # index updates, in commit order
        self._indexes: dict[str, EmbeddingIndex] = {}
        self._position = 0  # the store's change-log position the indexes reflect
        # Per model whose HNSW index builds in the background: the index changes since the
        # build's snapshot; under the lock.
        self._changes: dict[str, list[Change]] = {}
        self._promotions: list[threading.Thread] = []
        self._closing = threading.Event()
        self._saved = self._saved_indexes(index_dir) if index != "exact" else None
        self._save_lock = threading.Lock()  # one save at a time
        # The position of the newest saved files (None: the HNSW indexes are not saved as they
        # are) and the monotonic time of that save; under the lock.
        self._saved_position: int | None = None
        self._saved_at_s = time.monotonic()
        with self._lock:
            if self._saved is None or not self._load_saved(self._saved):
                self._rebuild(progress)
        self._follower: threading.Thread | None = None
        if self._shared is not None:
            self._follower = threading.Thread(
                target=self._follow, args=(self._shared,), name="gallery-follower", daemon=True
            )
            self._follower.start()
        self._saver: threading.Thread | None = None
        if self._saved is not None:
            self._saver = threading.Thread(
                target=self._save_when_due, name="gallery-saver", daemon=True
            )
            self._saver.start()

    def _saved_indexes(self, index_dir: Path | None) -> SavedIndexes | None:
        if index_dir is None:
            return None
        try:
            return SavedIndexes(index_dir, self.store.gallery_id, EMBEDDING_DIM)
        except (OSError, SavedIndexRefused) as error:  # a read-only folder, every slot taken
            log.warning("the gallery's indexes will not be saved in %s: %s", index_dir, error)
            return None

    def close(self) -> None:
        """Stop following and saving, save what changed since the last save, close the store.
        Closing again does nothing (an app whose lifespan runs twice closes it twice)."""
        if self._closing.is_set():
            return
        self._closing.set()
        if self._shared is not None:
            try:
                self._shared.wake()
            except Exception:  # the database away: the follower's poll ends it
                log.debug("could not wake the gallery follower", exc_info=True)
        if self._follower is not None:
            self._follower.join(timeout=FOLLOW_POLL_S * 4 + FOLLOW_BACKOFF_MAX_S)
        if self._saver is not None:  # a save in progress ends within SAVE_TIMEOUT_S
            self._saver.join()
        self.settle()
        if self._saved is not None:
            if self._position != self._saved_position:
                self._save_logged()
            self._saved.close()
        with self._lock:
            self.store.close()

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
        """Build every model's index from the store and swap them in (under the lock: no
        change is applied between the read and the swap)."""
        with self._lock:
            self._rebuild(progress)

    def _rebuild(self, progress: ProgressCallback | None = None) -> None:
        position, batches = self.store.load(_LOAD_BATCH)
        self._indexes = self._built_from(batches, progress)
        self._position = position
        self._saved_position = None  # a save is due (if an HNSW index was built)

    def _built_from(
        self, batches: Iterator[EmbeddingBatch], progress: ProgressCallback | None = None
    ) -> dict[str, EmbeddingIndex]:
        chunks: dict[str, tuple[list[NDArray[np.int64]], list[NDArray[np.float32]]]] = {}
        for batch in batches:
            labels, vectors = chunks.setdefault(batch.model_id, ([], []))
            labels.append(batch.labels)
            vectors.append(batch.vectors)
        indexes: dict[str, EmbeddingIndex] = {}
        for model_id, (labels, vectors) in chunks.items():
            all_labels = np.concatenate(labels)
            indexes[model_id] = _built(
                self._kind_for(len(all_labels)), all_labels, np.concatenate(vectors), progress
            )
        return indexes

    def _load_saved(self, saved: SavedIndexes) -> bool:
        """Under the lock: the indexes from this slot's newest saved files (the other models'
        from the store), caught up from the log; whether they were. A file that does not match
        is refused: one log line, the slot's files deleted, False (the caller rebuilds)."""
        start_s = time.perf_counter()
        files = saved.newest()
        if not files:
            log.info("no saved index in %s: building the indexes from the store", saved.folder)
            return False
        try:
            loaded = [saved.read(file) for file in files]
            position = min(each.position for each in loaded)
            if self.store.changes_since(position) is None:
                raise SavedIndexRefused(
                    f"{saved.name(loaded[0].model_id, position)}: the store's change log no "
                    f"longer reaches back to position {position} (pruned)"
                )
            self._indexes, self._position = self._with_store_models(saved, loaded)
        except SavedIndexRefused as refused:
            log.warning("saved index refused: %s; building the indexes from the store", refused)
            saved.discard(saved.files())
            return False
        self._position = position  # the log past it is replayed over every index: idempotent
        self._saved_position = position
        vectors = " + ".join(str(len(each.index)) for each in loaded)  # before the catch-up
        self._catch_up()
        log.info(
            "loaded the saved index (%s vectors at log position %d) and caught up to %d in %.1f s",
            vectors,
            position,
            self._position,
            time.perf_counter() - start_s,
        )
        return True

    def _with_store_models(
        self, saved: SavedIndexes, loaded: Sequence[LoadedIndex]
    ) -> tuple[dict[str, EmbeddingIndex], int]:
        """The loaded indexes and those of the other models, built from the store; the store's
        position. SavedIndexRefused for a saved index ahead of the store's log."""
        skipped = [each.model_id for each in loaded]
        store_position, batches = self.store.load(_LOAD_BATCH, skip_models=skipped)
        indexes = self._built_from(batches)
        newest = max(loaded, key=lambda each: each.position)
        if newest.position > store_position:
            raise SavedIndexRefused(
                f"{saved.name(newest.model_id, newest.position)}: it is ahead of the store's "
                f"change log ({newest.position} > {store_position}: a store restored from an "
                "older copy?)"
            )
        for each in loaded:
            indexes[each.model_id] = each.index
        return indexes, store_position

    def catch_up(self) -> None:
        """Apply what the store's log holds past this gallery's position (a log pruned past it
        reloads everything)."""
        with self._lock:
            self._catch_up()

    def _catch_up(self) -> None:
        while True:
            result = self.store.changes_since(self._position)
            if result is None:
                log.warning("the gallery's change log was pruned past this replica: reloading")
                self._rebuild()
                return
            position, changes = result
            self._apply(changes)
            if position == self._position:
                return
            self._position = position

    # -- saving -------------------------------------------------------------------------------

    def save_index(self) -> str | None:
        """Save the HNSW indexes as they are now in ``index_dir`` (:mod:`.saved`: a forked child
        writes them; matching and writes go on meanwhile) and wait for it; None when saved (or
        nothing to save: no HNSW index, or saved at this position already, by a save this one
        waited for), else why not (one line). ValueError without ``index_dir``."""
        if self._saved is None:
            raise ValueError("this gallery has no index_dir to save its indexes in")
        with self._save_lock:
            start_s = time.perf_counter()
            with self._lock:  # the child's indexes are exactly those of one position
                hnsw = {m: i for m, i in self._indexes.items() if isinstance(i, HnswIndex)}
                if not hnsw or self._saved_position == self._position:
                    return None
                position = self._position
                pid, pipe = self._saved.start_writing(position, hnsw)
            forked_s = time.perf_counter() - start_s  # what matching waited for
            failure = self._saved.finish_writing(pid, pipe)
            if failure is None:
                with self._lock:
                    self._saved_position, self._saved_at_s = position, time.monotonic()
                log.info(
                    "saved the gallery's index (%s vectors at log position %d) in %.1f s; the "
                    "fork paused matching for %.0f ms",
                    " + ".join(str(len(index)) for index in hnsw.values()),
                    position,
                    time.perf_counter() - start_s,
                    forked_s * 1000,
                )
            return failure

    def _save_logged(self) -> None:
        try:
            failure = self.save_index()
        except Exception as error:  # the index stays in memory: a later save may work
            failure = str(error)
        if failure is not None:
            log.warning("saving the gallery's index failed: %s", failure)

    def _save_due(self) -> bool:
        with self._lock:
            if not any(isinstance(i, HnswIndex) for i in self._indexes.values()):
                return False
            if self._saved_position is None:
                return True
            behind = self._position - self._saved_position
            waited_s = time.monotonic() - self._saved_at_s
        return behind >= SAVE_AFTER_CHANGES or (behind > 0 and waited_s >= SAVE_AFTER_S)

    def _save_when_due(self) -> None:
        """The saver thread: a save when one is due (module docstring), checked at once and
        then every :data:`SAVE_CHECK_S`."""
        while not self._closing.is_set():
            if self._save_due():
                self._save_logged()
            self._closing.wait(SAVE_CHECK_S)

    def _follow(self, shared: SharedGalleryStore) -> None:
        """The follower thread: wait for a notification (or the poll), catch up; on a failure,
        log it and retry with back-off (the log holds what was missed meanwhile)."""
        backoff_s = FOLLOW_BACKOFF_S
        while not self._closing.is_set():
            try:
                shared.wait_for_changes(FOLLOW_POLL_S)
                if self._closing.is_set():
                    return
                self.catch_up()
                backoff_s = FOLLOW_BACKOFF_S
            except Exception as error:  # the database away: keep serving, retry
                log.warning("following the gallery's change log failed (%s); retrying", error)
                self._closing.wait(backoff_s)
                backoff_s = min(backoff_s * 2, FOLLOW_BACKOFF_MAX_S)

    def _apply(self, changes: Sequence[Change]) -> None:
        for change in changes:
            if change.vectors is None:
                self._index_remove(change)
            else:
                self._index_add(change)

    def _index_add(self, change: Change) -> None:
        """Add to the model's index the labels it does not hold yet (a saved index catches up
        from its own position over indexes that may hold some). An exact index that grows past
        ``exact_max_embeddings`` (``index="auto"``) starts an HNSW build in a background thread
        (:meth:`_promote`): matching stays exact until it is swapped in."""
        assert change.vectors is not None
        index = self._indexes.get(change.model_id)
        if index is None:
            index = _built(
                self._kind_for(len(change.labels)), change.labels[:0], change.vectors[:0]
            )
            self._indexes[change.model_id] = index
        fresh = ~index.contains(change.labels)
        if not fresh.any():
            return
        if not fresh.all():
            change = Change(change.model_id, change.labels[fresh], change.vectors[fresh])
        assert change.vectors is not None
        index.add(change.labels, change.vectors.astype(np.float32))
        if change.model_id in self._changes:
            self._changes[change.model_id].append(change)
        elif isinstance(index, ExactIndex) and self._kind_for(len(index)) == "hnsw":
            self._changes[change.model_id] = []
            thread = threading.Thread(
                target=self._promote, args=(change.model_id, *index.items()), daemon=True
            )
            self._promotions.append(thread)
            thread.start()

    def _index_remove(self, change: Change) -> None:
        index = self._indexes.get(change.model_id)
        if index is not None:
            index.remove(change.labels)
        if change.model_id in self._changes:
            self._changes[change.model_id].append(change)

    def _promote(
        self, model_id: str, labels: NDArray[np.int64], vectors: NDArray[np.float32]
    ) -> None:
        """Build an HNSW index of ``vectors`` without the lock (writes go on and are logged in
        ``_changes``), then, under it, replay the log and swap the index in."""
        try:
            hnsw = _built("hnsw", labels, vectors)
        except Exception:  # the exact index stays: slower matching, same answers
            log.exception("building the HNSW index of %s failed; matching stays exact", model_id)
            with self._lock:
                del self._changes[model_id]
            return
        with self._lock:
            for change in self._changes.pop(model_id):
                if change.vectors is None:
                    hnsw.remove(change.labels)
                else:
                    hnsw.add(change.labels, change.vectors)
            self._indexes[model_id] = hnsw
            self._saved_position = None  # a new HNSW index: a save is due

    def settle(self, timeout_s: float | None = None) -> bool:
        """Wait until background index builds have finished; whether they have."""
        for thread in list(self._promotions):
            thread.join(timeout_s)
        return not any(thread.is_alive() for thread in self._promotions)

    # -- writes -------------------------------------------------------------------------------

    def enroll(self, name: str, model_id: str, embeddings: NDArray[np.float32]) -> IdentityRecord:
        """Create identity ``name`` with ``embeddings`` (n, 128) in one transaction.

        Raises DuplicateName when an identity has the same :func:`name_key`; the check runs in
        the write transaction, so no other writer can slip the same name in between.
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
            checked.append(NewIdentity(cleaned, name_key(cleaned), embeddings.astype(np.float32)))
        with self._lock:
            records = self.store.enroll(checked, model_id)
            self._catch_up()
        return records

    def add_images(
        self, identity_id: str, model_id: str, embeddings: NDArray[np.float32]
    ) -> IdentityRecord:
        """Add ``embeddings`` (n, 128) to an existing identity in one transaction."""
        _check_embeddings(embeddings)
        with self._lock:
            self.store.add_embeddings(identity_id, model_id, embeddings.astype(np.float32))
            self._catch_up()
        return self.get(identity_id)

    def delete(self, identity_id: str) -> None:
        """Delete the identity and its embeddings (one transaction), then drop them from the
        indexes."""
        with self._lock:
            self.store.delete(identity_id)
            self._catch_up()

    # -- reads (no gallery lock) --------------------------------------------------------------

    def list(self) -> list[IdentityRecord]:
        """Every identity, ordered by (created_at, name); see :meth:`list_page` for a bounded
        listing."""
        return self.store.list_all()

    def list_page(self, limit: int, cursor: str | None = None) -> _Page:
        """Up to ``limit`` (1..:data:`MAX_PAGE_LIMIT`) identities after ``cursor`` (None: from
        the first), ordered by (created_at, id); and the cursor of the next page (None after the
        last). Raises InvalidCursor for a cursor not handed out by this method."""
        if not 1 <= limit <= MAX_PAGE_LIMIT:
            raise ValueError(f"limit must be in 1..{MAX_PAGE_LIMIT}, got {limit}")
        after = decode_cursor(cursor) if cursor is not None else None
        rows = self.store.list_after(after, limit + 1)
        page = rows[:limit]
        if len(rows) <= limit:
            return page, None
        return page, encode_cursor(page[-1].created_at, page[-1].id)

    def get(self, identity_id: str) -> IdentityRecord:
        """The identity with ``identity_id`` (a primary-key lookup); IdentityNotFound if none."""
        return self.store.get(identity_id)

    def count(self) -> int:
        """Identities in the store (a kept total)."""
        return self.store.count()

    def embedding_count(self) -> int:
        """Embeddings in the store, all models (a kept total)."""
        return self.store.embedding_count()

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
        owners = self.store.owners(labels.tolist())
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


def _check_embeddings(embeddings: NDArray[np.float32]) -> None:
    if embeddings.ndim != 2 or embeddings.shape[1] != EMBEDDING_DIM or len(embeddings) == 0:
        raise ValueError(
            f"expected embeddings of shape (n>0, {EMBEDDING_DIM}), got {embeddings.shape}"
        )
    if not np.all(np.isfinite(embeddings)):
        raise ValueError("embeddings must be finite")
