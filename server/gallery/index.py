"""Embedding indexes for the gallery: exact (numpy) and approximate (HNSW, usearch).

An index holds (label, vector) pairs: a label is an int64 (the gallery uses the embeddings
table's row id), a vector 128 float32 values. :meth:`EmbeddingIndex.search` returns the
``k`` labels nearest to each query by Euclidean distance, nearest first, with the distances.

Thread safety: writes (``add``, ``remove``) are serialised by the index's own writer lock;
searches take no lock of ours. :class:`ExactIndex` publishes an immutable snapshot that a write
replaces in one assignment, so a search reads either the state before a write or after it, and
its matrix product runs outside the GIL (BLAS), beside other searches and writes.
:class:`HnswIndex`: usearch's Python binding holds the GIL for the whole of each call (its C++
graph is only safe that way: growing its capacity must not overlap any search, and concurrent
calls would share one search context), so its calls are mutually exclusive; large batches are
added in slices of :data:`HNSW_ADD_SLICE` so that a search waits at most one slice.

Which index, and the size where the exact index gives way to HNSW: see docs/gallery.md.
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol

import numpy as np
from numpy.typing import NDArray

IndexKind = Literal["exact", "hnsw"]

Labels = NDArray[np.int64]
Vectors = NDArray[np.float32]

#: Vectors per usearch ``add`` call in a large batch: each call holds the GIL (a search waits
#: for it) and runs on every core; 256 took 0.07-0.11 s (p50) on 2 shared cores at 30,000 vectors.
HNSW_ADD_SLICE = 256

#: Padding label of :meth:`EmbeddingIndex.search` rows with fewer than ``k`` results.
NO_LABEL = -1

#: HNSW parameters (usearch): edges per node, candidate list while inserting and searching.
#: Measured on the benchmark's identities (docs/gallery.md): at 1M identities, searching with 128
#: gave recall@1 0.985-0.994, with 256 0.998 (query p50 1.75 ms on 2 shared cores).
HNSW_CONNECTIVITY = 16
HNSW_EXPANSION_ADD = 128
HNSW_EXPANSION_SEARCH = 256


class EmbeddingIndex(Protocol):
    """What the gallery asks of an index (see the module docstring)."""

    kind: IndexKind

    def __len__(self) -> int:
        """Vectors held (removed ones excluded)."""
        ...

    def add(self, labels: Labels, vectors: Vectors) -> None:
        """Add ``vectors`` (n, dim) under ``labels`` (n,), labels not yet in the index."""
        ...

    def remove(self, labels: Labels) -> None:
        """Remove the vectors of ``labels``; labels not in the index are ignored."""
        ...

    def contains(self, labels: Labels) -> NDArray[np.bool_]:
        """Whether each of ``labels`` (n,) is held (not removed), shape (n,)."""
        ...

    def search(self, queries: Vectors, k: int) -> tuple[Labels, NDArray[np.float32]]:
        """The ``k`` nearest labels of each query (m, dim), shapes (m, k): labels nearest first
        (:data:`NO_LABEL` past the index's size) and their Euclidean distances (inf there)."""
        ...

    def memory_bytes(self) -> int:
        """Bytes the index holds (vectors and graph), for the benchmark."""
        ...


def _as_rows(vectors: Vectors, dim: int) -> Vectors:
    rows = np.ascontiguousarray(vectors, dtype=np.float32)
    if rows.ndim != 2 or rows.shape[1] != dim:
        raise ValueError(f"expected vectors of shape (n, {dim}), got {rows.shape}")
    return rows


@dataclass(frozen=True)
class _Snapshot:
    """What one search reads: rows ``[:size]`` of the buffers. Rows below ``size`` are never
    written again (a removal copies ``alive``), so a snapshot stays valid while writes go on."""

    vectors: Vectors  # (capacity, dim)
    norms: NDArray[np.float32]  # (capacity,) squared norms
    labels: Labels  # (capacity,)
    alive: NDArray[np.bool_]  # (capacity,)
    size: int
    live: int


class ExactIndex:
    """Brute force: one matrix product per batch of queries over every live vector.

    Squared distances ``|v|^2 - 2 v.q + |q|^2`` pick the ``k`` candidates; their distances are
    then computed directly (``|v - q|``), so a distance is exact even near zero, where the
    expanded form loses float32 digits. Appends fill spare capacity (doubled when full);
    removals copy the ``alive`` mask; the buffers are compacted when half the rows are dead.
    """

    kind: IndexKind = "exact"

    def __init__(self, dim: int) -> None:
        self.dim = dim
        self._write_lock = threading.Lock()
        self._positions: dict[int, int] = {}  # label -> row, guarded by the writer lock
        self._snapshot = self._empty(16)

    def _empty(self, capacity: int) -> _Snapshot:
        return _Snapshot(
            np.zeros((capacity, self.dim), np.float32),
            np.zeros(capacity, np.float32),
            np.full(capacity, NO_LABEL, np.int64),
            np.zeros(capacity, np.bool_),
            0,
            0,
        )

    def __len__(self) -> int:
        return self._snapshot.live

    def memory_bytes(self) -> int:
        s = self._snapshot
        return int(s.vectors.nbytes + s.norms.nbytes + s.labels.nbytes + s.alive.nbytes)

    def items(self) -> tuple[Labels, Vectors]:
        """Copies of the live labels (n,) and vectors (n, dim), in insertion order."""
        s = self._snapshot
        keep = np.flatnonzero(s.alive[: s.size])
        return s.labels[keep], s.vectors[keep]

    def add(self, labels: Labels, vectors: Vectors) -> None:
        rows = _as_rows(vectors, self.dim)
        labels = np.asarray(labels, dtype=np.int64)
        if len(labels) != len(rows):
            raise ValueError("one label per vector")
        with self._write_lock:
            old = self._snapshot
            end = old.size + len(rows)
            s = old if end <= len(old.labels) else self._grown(old, end)
            s.vectors[old.size : end] = rows
            s.norms[old.size : end] = np.einsum("ij,ij->i", rows, rows)
            s.labels[old.size : end] = labels
            s.alive[old.size : end] = True
            for offset, label in enumerate(labels.tolist()):
                self._positions[label] = old.size + offset
            self._snapshot = _Snapshot(
                s.vectors, s.norms, s.labels, s.alive, end, old.live + len(rows)
            )

    def _grown(self, old: _Snapshot, needed: int) -> _Snapshot:
        capacity = max(needed, 2 * len(old.labels))
        new = self._empty(capacity)
        for name in ("vectors", "norms", "labels", "alive"):
            getattr(new, name)[: old.size] = getattr(old, name)[: old.size]
        return _Snapshot(new.vectors, new.norms, new.labels, new.alive, old.size, old.live)

    def contains(self, labels: Labels) -> NDArray[np.bool_]:
        positions = self._positions
        return np.array([int(label) in positions for label in labels.tolist()], np.bool_)

    def remove(self, labels: Labels) -> None:
        with self._write_lock:
            old = self._snapshot
            rows = [
                self._positions.pop(int(label))
                for label in np.asarray(labels).tolist()
                if int(label) in self._positions
            ]
            if not rows:
                return
            alive = old.alive.copy()  # readers of ``old`` keep their mask
            alive[rows] = False
            live = old.live - len(rows)
            snapshot = _Snapshot(old.vectors, old.norms, old.labels, alive, old.size, live)
            self._snapshot = self._compacted(snapshot) if live * 2 < old.size else snapshot

    def _compacted(self, s: _Snapshot) -> _Snapshot:
        keep = np.flatnonzero(s.alive[: s.size])
        new = self._empty(max(16, 2 * len(keep)))
        n = len(keep)
        new.vectors[:n], new.norms[:n] = s.vectors[keep], s.norms[keep]
        new.labels[:n], new.alive[:n] = s.labels[keep], True
        self._positions = {int(label): row for row, label in enumerate(new.labels[:n].tolist())}
        return _Snapshot(new.vectors, new.norms, new.labels, new.alive, n, n)

    def search(self, queries: Vectors, k: int) -> tuple[Labels, NDArray[np.float32]]:
        q = _as_rows(queries, self.dim)
        s = self._snapshot  # one read: everything below comes from this snapshot
        out_labels = np.full((len(q), k), NO_LABEL, np.int64)
        out_distances = np.full((len(q), k), np.inf, np.float32)
        if s.live == 0 or k <= 0:
            return out_labels, out_distances
        vectors = s.vectors[: s.size]
        scores = s.norms[: s.size][None, :] - 2.0 * (q @ vectors.T)  # |v|^2 - 2 v.q
        if s.live != s.size:  # removed rows lie among the live ones until compaction
            scores[:, ~s.alive[: s.size]] = np.inf
        found = min(k, s.live)
        candidates = np.argpartition(scores, found - 1, axis=1)[:, :found]
        for row, rows in enumerate(candidates):
            distances = np.linalg.norm(vectors[rows] - q[row], axis=1)
            order = np.argsort(distances, kind="stable")
            out_labels[row, :found] = s.labels[rows[order]]
            out_distances[row, :found] = distances[order]
        return out_labels, out_distances


class HnswIndex:
    """usearch's HNSW graph (L2), float32 vectors, keys = labels.

    usearch returns squared L2 distances; :meth:`search` returns their square roots. A removed
    key is marked deleted in the graph at once: searches still walk through it but never
    return it.
    """

    kind: IndexKind = "hnsw"

    def __init__(
        self,
        dim: int,
        connectivity: int = HNSW_CONNECTIVITY,
        expansion_add: int = HNSW_EXPANSION_ADD,
        expansion_search: int = HNSW_EXPANSION_SEARCH,
    ) -> None:
        from usearch.index import Index

        self.dim = dim
        self.connectivity = connectivity
        self._write_lock = threading.Lock()
        self._index = Index(
            ndim=dim,
            metric="l2sq",
            dtype="f32",
            connectivity=connectivity,
            expansion_add=expansion_add,
            expansion_search=expansion_search,
        )

    def save(self, path: Path) -> None:
        """Write the graph and vectors to ``path`` (usearch's format; removed labels stay marked
        removed). One usearch call: it holds the GIL throughout (the gallery saves in a forked
        child, :mod:`.saved`)."""
        self._index.save(os.fspath(path))

    def load(self, path: Path) -> None:
        """Replace what this (empty) index holds by the file :meth:`save` wrote; the search and
        insertion parameters stay this object's. RuntimeError/ValueError for a file usearch
        cannot read."""
        self._index.load(os.fspath(path))

    def __len__(self) -> int:
        return len(self._index)

    def memory_bytes(self) -> int:
        return int(self._index.memory_usage)

    def add(
        self, labels: Labels, vectors: Vectors, progress: ProgressCallback | None = None
    ) -> None:
        """Add (see :class:`EmbeddingIndex`); ``progress(done, total)`` during a large batch."""
        rows = _as_rows(vectors, self.dim)
        keys = np.ascontiguousarray(labels, dtype=np.uint64)
        if len(keys) != len(rows):
            raise ValueError("one label per vector")
        if len(rows) == 0:
            return
        with self._write_lock:
            # In slices: each usearch call holds the GIL (see the module docstring); this also
            # reports progress (usearch's own callback needs evaluated annotations).
            for start in range(0, len(rows), HNSW_ADD_SLICE):
                end = start + HNSW_ADD_SLICE
                self._index.add(keys[start:end], rows[start:end])
                if progress is not None:
                    progress(min(end, len(rows)), len(rows))

    def contains(self, labels: Labels) -> NDArray[np.bool_]:
        keys = np.ascontiguousarray(labels, dtype=np.uint64)
        return np.asarray(self._index.contains(keys), dtype=np.bool_).reshape(-1)

    def remove(self, labels: Labels) -> None:
        with self._write_lock:
            present = labels[self.contains(labels)]
            if len(present):
                self._index.remove(np.ascontiguousarray(present, dtype=np.uint64))

    def search(self, queries: Vectors, k: int) -> tuple[Labels, NDArray[np.float32]]:
        q = _as_rows(queries, self.dim)
        out_labels = np.full((len(q), k), NO_LABEL, np.int64)
        out_distances = np.full((len(q), k), np.inf, np.float32)
        if len(self._index) == 0 or k <= 0 or len(q) == 0:
            return out_labels, out_distances
        matches = self._index.search(q, k)
        keys = np.asarray(matches.keys).reshape(len(q), -1)
        distances = np.asarray(matches.distances, dtype=np.float32).reshape(len(q), -1)
        # One query gives usearch's Matches (only the found keys), several its BatchMatches
        # (padded rows and their counts).
        counts = (
            np.asarray(getattr(matches, "counts"))  # noqa: B009 (absent on Matches)
            if len(q) > 1
            else np.array([keys.shape[1]])
        )
        for row, count in enumerate(counts.tolist()):
            out_labels[row, :count] = keys[row, :count].astype(np.int64)
            out_distances[row, :count] = np.sqrt(np.maximum(distances[row, :count], 0.0))
        return out_labels, out_distances


class ProgressCallback(Protocol):
    def __call__(self, done: int, total: int) -> object: ...


def create_index(kind: IndexKind, dim: int) -> EmbeddingIndex:
    """An empty index of ``kind``."""
    if kind == "exact":
        return ExactIndex(dim)
    return HnswIndex(dim)
