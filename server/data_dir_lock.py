"""One server per data dir: an exclusive ``flock`` on ``<data_dir>/server.lock``.

The SQLite gallery is opened by one process only: a second server on the same data dir would
keep its own in-memory embedding matrix, blind to the other's enrolments. The lock file holds
the PID of the process that holds the lock. The kernel releases the lock when that process
exits, however it exits (``kill -9`` included), so a stale file never blocks a restart; the
file itself is never removed (removing it would let two processes lock two different files).
"""

from __future__ import annotations

import fcntl
import os
import time
from pathlib import Path
from types import TracebackType

from activeface.errors import ActivefaceError
from activeface.private import make_private, private_dir

LOCK_FILE_NAME = "server.lock"


class DataDirLocked(ActivefaceError):
    """Another process holds the data dir's lock; ``pid`` is the one its lock file names."""

    def __init__(self, data_dir: Path, lock_path: Path, pid: int | None) -> None:
        holder = f"pid {pid}" if pid is not None else "a process whose pid is not readable"
        super().__init__(
            f"the data dir {data_dir} is in use by another activeface server ({holder}, lock "
            f"{lock_path}); stop that server or give this one another --data-dir"
        )
        self.pid = pid


class DataDirLock:
    """The exclusive lock of one data dir, held from :meth:`acquire` until :meth:`release`
    (or the process's exit). Use as a context manager."""

    def __init__(self, data_dir: Path) -> None:
        self.data_dir = data_dir
        self.path = data_dir / LOCK_FILE_NAME
        self._fd: int | None = None

    def acquire(self) -> DataDirLock:
        """Take the lock, without waiting; raises DataDirLocked when another process has it."""
        private_dir(self.data_dir)  # 0700 where made here: it holds faces and keys
        # O_NOFOLLOW: never lock (or write a PID into) whatever a planted symlink points at.
        # 0600 like every file of the data dir; an older server's 0644 lock is made so too.
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
        make_private(self.path)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = _holder_pid(fd)
            os.close(fd)
            raise DataDirLocked(self.data_dir, self.path, pid) from None
        except BaseException:
            os.close(fd)
            raise
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        """Empty the lock file (no PID of a process that is gone) and let the lock go."""
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            os.ftruncate(fd, 0)
        finally:
            os.close(fd)  # closing the last descriptor releases the flock

    def __enter__(self) -> DataDirLock:
        return self.acquire()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.release()


def _holder_pid(fd: int, wait_s: float = 1.0) -> int | None:
    """The PID in the lock file. The holder writes it right after it took the lock, so an empty
    file is read again for up to ``wait_s``."""
    deadline = time.monotonic() + wait_s
    while True:
        text = os.pread(fd, 64, 0).decode("ascii", errors="replace").strip()
        if text.isdigit():
            return int(text)
        if time.monotonic() >= deadline:
            return None
        time.sleep(0.02)
