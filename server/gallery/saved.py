"""Saved HNSW indexes: a replica's HNSW graphs on disk, so that a restart loads them in seconds
instead of rebuilding them (~0.5 ms per embedding on 2 cores: 8-10 minutes at a million).

**Files.** One per gallery and model, in the gallery's index folder (a SQLite gallery's own
folder; a PostgreSQL replica's data dir)::

    index-<gallery id>-<model digest>-<position>.r<slot>.hnsw

``gallery id``: the store's (:attr:`~.store.GalleryStore.gallery_id`, 32 hex digits);
``model digest``: the first 16 hex digits of the sha256 of the model id the embeddings are
stored under; ``position``: the store's change-log position the index reflects; ``slot``: the
saving process's (below). The content: usearch's file (graph and vectors; removed labels
marked), then a JSON trailer (format, gallery id, model id, position, vectors, HNSW
parameters, payload length) with the crc32 of both and a magic: a file cut short or changed
anywhere is refused before usearch reads it. Mode 0600, like the store: embeddings are
biometric data.

**Slots.** Replicas of one PostgreSQL gallery may share a data dir: each process takes the
first free slot (an exclusive ``flock`` on ``index-<gallery id>.r<slot>.lock``, released by the
kernel however the process ends) and reads and writes only that slot's files, so two replicas
on one host never write, replace or delete each other's file.

**Writing** (:meth:`SavedIndexes.start_writing`): the gallery forks under its index lock, so the
child holds a copy-on-write snapshot of the indexes exactly at one position, and the parent
goes on matching and writing at once (usearch's save holds the GIL for the whole call: 0.25 s
at 200,000 vectors in the server process would stall every match; the fork stalls it for the
page-table copy only, measured in docs/gallery.md), at a lower CPU priority (it yields the
cores to matching). The child writes a temporary file
(``.<name>.<pid>.tmp``), fsyncs it, renames it over the final name (atomic), fsyncs the folder
and deletes the slot's older files. A child whose parent died meanwhile renames nothing. A kill
at any point leaves the previous file or the new one, never a partial file under a final name;
temporary files left by a kill are deleted when the slot is next taken.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import re
import select
import signal
import struct
import zlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from activeface.errors import ActivefaceError
from activeface.private import create_private_file, make_private, private_dir
from activeface.server.gallery.index import HNSW_CONNECTIVITY, HnswIndex

#: The trailer's layout version; another is refused.
FORMAT = 1

#: After the JSON trailer: its length, the crc32 of the payload and of the JSON, the magic.
_TAIL = struct.Struct("<QII8s")
_MAGIC = b"AFHNSW\x00\x01"

#: Slots tried for a free one (replicas sharing one data dir).
MAX_SLOTS = 64

#: A save not finished after this is killed (a million vectors take seconds).
SAVE_TIMEOUT_S = 600.0

#: The saving child's niceness, added to the server's: on a busy machine the save waits for
#: the CPU, matching does not wait for the save.
SAVE_NICENESS = 10

_READ_BLOCK = 1 << 20


class SavedIndexRefused(ActivefaceError):
    """A saved index that does not match the gallery (its message: which file and why, one
    line); the gallery rebuilds from the store instead."""


def model_digest(model_id: str) -> str:
    """The 16 hex digits naming ``model_id``'s files."""
    return hashlib.sha256(model_id.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class SavedFile:
    """One saved index file, by its name."""

    path: Path
    digest: str
    position: int


@dataclass(frozen=True)
class LoadedIndex:
    """A saved index read back: the model it holds and the log position it reflects."""

    model_id: str
    position: int
    index: HnswIndex


def _crc32(path: Path, length: int) -> int:
    crc = 0
    with path.open("rb") as handle:
        left = length
        while left > 0:
            block = handle.read(min(_READ_BLOCK, left))
            if not block:
                break
            crc = zlib.crc32(block, crc)
            left -= len(block)
    return crc


class SavedIndexes:
    """The saved indexes of gallery ``gallery_id`` in ``folder``, one slot of them (taken here,
    held until :meth:`close` or the process's end). ``dim``: the vectors' dimension."""

    def __init__(self, folder: Path, gallery_id: str, dim: int) -> None:
        self.folder = private_dir(folder)
        self.gallery_id = gallery_id
        self.dim = dim
        self.slot, self._lock_fd = self._take_slot()
        self._pattern = re.compile(
            rf"index-{gallery_id}-([0-9a-f]{{16}})-(\d+)\.r{self.slot}\.hnsw"
        )
        for left in folder.glob(f".index-{gallery_id}-*.r{self.slot}.hnsw.*.tmp"):
            left.unlink(missing_ok=True)  # a save killed midway

    def _take_slot(self) -> tuple[int, int]:
        for slot in range(MAX_SLOTS):
            path = self.folder / f"index-{self.gallery_id}.r{slot}.lock"
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
            make_private(path)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                continue
            return slot, fd
        raise SavedIndexRefused(
            f"all {MAX_SLOTS} index slots of {self.folder} are taken by running processes"
        )

    def close(self) -> None:
        """Give the slot back (the files stay for the next process); again, nothing: a second
        ``os.close`` could close a descriptor the number was reused for."""
        if self._lock_fd >= 0:
            os.close(self._lock_fd)
            self._lock_fd = -1

    def name(self, model_id: str, position: int) -> str:
        return f"index-{self.gallery_id}-{model_digest(model_id)}-{position}.r{self.slot}.hnsw"

    def files(self) -> list[SavedFile]:
        """This slot's files, newest position first."""
        found = []
        for path in self.folder.iterdir():
            matched = self._pattern.fullmatch(path.name)
            if matched is not None:
                found.append(SavedFile(path, matched[1], int(matched[2])))
        return sorted(found, key=lambda file: -file.position)

    def newest(self) -> list[SavedFile]:
        """The newest file of each model in this slot."""
        by_digest: dict[str, SavedFile] = {}
        for file in self.files():
            by_digest.setdefault(file.digest, file)
        return list(by_digest.values())

    def discard(self, files: Iterable[SavedFile]) -> None:
        for file in files:
            file.path.unlink(missing_ok=True)

    # -- reading ------------------------------------------------------------------------------

    def read(self, file: SavedFile) -> LoadedIndex:
        """The index ``file`` holds, checked (trailer, checksums, gallery, model, parameters);
        SavedIndexRefused, naming the file and the reason, for anything else."""
        try:
            meta, payload_bytes = self._trailer(file)
        except OSError as error:
            raise SavedIndexRefused(f"{file.path.name}: unreadable ({error.strerror})") from None
        expected = {
            "format": FORMAT,
            "gallery_id": self.gallery_id,
            "position": file.position,
            "payload_bytes": payload_bytes,
            "ndim": self.dim,
            "connectivity": HNSW_CONNECTIVITY,
            "metric": "l2sq",
            "dtype": "f32",
        }
        for key, value in expected.items():
            if meta.get(key) != value:
                raise SavedIndexRefused(
                    f"{file.path.name}: its {key} is {meta.get(key)!r}, this gallery's {value!r}"
                )
        if model_digest(str(meta.get("model_id"))) != file.digest:
            raise SavedIndexRefused(
                f"{file.path.name}: it holds model {meta.get('model_id')!r}, another model than "
                "its name says"
            )
        if _crc32(file.path, payload_bytes) != meta["payload_crc32"]:
            raise SavedIndexRefused(f"{file.path.name}: corrupt (its checksum does not match)")
        index = HnswIndex(self.dim)
        try:
            index.load(file.path)
        except (RuntimeError, ValueError) as error:
            raise SavedIndexRefused(f"{file.path.name}: usearch cannot read it ({error})") from None
        if len(index) != meta["vectors"]:
            raise SavedIndexRefused(
                f"{file.path.name}: {len(index)} vectors read, {meta['vectors']} saved"
            )
        return LoadedIndex(str(meta["model_id"]), file.position, index)

    @staticmethod
    def _trailer(file: SavedFile) -> tuple[dict[str, object], int]:
        """The JSON trailer and the payload's length; SavedIndexRefused for a file without an
        intact trailer (cut short, or not ours)."""
        size = file.path.stat().st_size
        with file.path.open("rb") as handle:
            if size >= _TAIL.size:
                handle.seek(size - _TAIL.size)
                meta_bytes, payload_crc, meta_crc, magic = _TAIL.unpack(handle.read(_TAIL.size))
                payload_bytes = size - _TAIL.size - meta_bytes
                if magic == _MAGIC and payload_bytes >= 0:
                    handle.seek(payload_bytes)
                    raw = handle.read(meta_bytes)
                    if zlib.crc32(raw) == meta_crc:
                        with contextlib.suppress(ValueError):  # not JSON: not ours
                            meta: dict[str, object] = json.loads(raw)
                            meta["payload_crc32"] = payload_crc
                            return meta, payload_bytes
        raise SavedIndexRefused(f"{file.path.name}: truncated or not a saved index (no trailer)")

    # -- writing ------------------------------------------------------------------------------

    def start_writing(self, position: int, indexes: Mapping[str, HnswIndex]) -> tuple[int, int]:
        """Fork a child that saves ``indexes`` (model id -> index, as they are now) as this
        slot's files of ``position`` (module docstring); its pid and the read end of a pipe it
        writes its error to (closed at its exit). Call under the lock that keeps the indexes
        still; :meth:`finish_writing` waits for it."""
        parent = os.getpid()
        read_end, write_end = os.pipe()
        pid = os.fork()
        if pid == 0:  # the child: no Python thread but this one, no logging, never returns
            code = 1
            try:
                os.close(read_end)
                os.close(self._lock_fd)  # the slot lock stays the parent's alone
                os.nice(SAVE_NICENESS)
                self._write(position, indexes, parent)
                code = 0
            except BaseException as error:  # told to the parent, which logs it
                with contextlib.suppress(OSError):
                    os.write(write_end, str(error).encode()[:1000] or repr(error).encode())
            finally:
                os._exit(code)
        os.close(write_end)
        return pid, read_end

    def finish_writing(self, pid: int, read_end: int) -> str | None:
        """Wait for the child of :meth:`start_writing` (at most :data:`SAVE_TIMEOUT_S`); None
        when it saved, else why not (one line)."""
        try:
            ready, _, _ = select.select([read_end], [], [], SAVE_TIMEOUT_S)
            if not ready:
                os.kill(pid, signal.SIGKILL)
            message = b"".join(iter(lambda: os.read(read_end, 4096), b"")).decode(errors="replace")
        finally:
            os.close(read_end)
        _, status = os.waitpid(pid, 0)
        if not ready:
            return f"the save took longer than {SAVE_TIMEOUT_S:.0f} s and was stopped"
        if os.waitstatus_to_exitcode(status) != 0:
            return message or f"the saving process ended with status {status}"
        return None

    def _write(self, position: int, indexes: Mapping[str, HnswIndex], parent: int) -> None:
        """In the child: each index to a temporary file, fsync, rename over its final name;
        then the folder fsynced and this slot's other files deleted."""
        written = set()
        for model_id, index in indexes.items():
            final = self.folder / self.name(model_id, position)
            temporary = self.folder / f".{final.name}.{os.getpid()}.tmp"
            os.close(create_private_file(temporary))  # 0600 before usearch writes into it
            index.save(temporary)
            payload_bytes = temporary.stat().st_size
            meta = json.dumps(
                {
                    "format": FORMAT,
                    "gallery_id": self.gallery_id,
                    "model_id": model_id,
                    "position": position,
                    "vectors": len(index),
                    "payload_bytes": payload_bytes,
                    "ndim": index.dim,
                    "connectivity": index.connectivity,
                    "metric": "l2sq",
                    "dtype": "f32",
                }
            ).encode()
            tail = _TAIL.pack(len(meta), _crc32(temporary, payload_bytes), zlib.crc32(meta), _MAGIC)
            with temporary.open("ab") as handle:
                handle.write(meta + tail)
                handle.flush()
                os.fsync(handle.fileno())
            if os.getppid() != parent:  # the server died meanwhile: its successor owns the slot
                temporary.unlink()
                raise SavedIndexRefused("the server exited during the save")
            os.replace(temporary, final)
            written.add(final)
        folder_fd = os.open(self.folder, os.O_RDONLY)
        try:
            os.fsync(folder_fd)
        finally:
            os.close(folder_fd)
        self.discard(file for file in self.files() if file.path not in written)
