"""The edge's answer to a service that refuses its key (401/403): stop asking, say so once, and
ask again when the key file changes or a backoff with a ceiling expires.

A refused key is neither an outage (the circuit breaker's case: the service is down, a retry
may work in seconds) nor a bad request (413/422: the next image may fit). It will be refused
again until someone changes the key, so the edge stops uploading: each *stay* is a hover.
It tries again

- at once when the key file changes (its inode, size or mtime: ``activeface keys rotate`` and
  an editor's save both show), with the key now in it, or
- after ``backoff_s`` with one trial request, doubling after each refused trial up to
  ``backoff_max_s`` (60 s by default: at most one upload a minute while the key is wrong).

Said once per change: the first refusal (and a refusal of another kind, say ``missing_api_key``
then ``wrong_api_key``), a key read from a changed file, and the service accepting the key
again, each in one log line; repeated refusals of one kind are only counted.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

from activeface.client.http import ServiceError
from activeface.private import UnsafeFileError, read_key_file

log = logging.getLogger(__name__)

#: What the service answers to a key it will not take (docs/api.md, Keys).
KEY_REFUSALS = frozenset({401, 403})


def refuses_key(error: BaseException) -> bool:
    """Whether ``error`` is the service refusing the key (401/403), not this one request."""
    return isinstance(error, ServiceError) and error.status in KEY_REFUSALS


class KeyFileWatch:
    """The key file's signature (inode, size, mtime, ctime): :meth:`changed` reads the key
    again when it moved, at the cost of one ``stat``."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._seen = self._signature()

    def _signature(self) -> tuple[int, ...] | None:
        try:
            found = os.stat(self.path)
        except OSError:
            return None
        return (found.st_ino, found.st_size, found.st_mtime_ns, found.st_ctime_ns)

    def changed(self) -> str | None:
        """The key in the file if the file changed since last asked (and reads), else None."""
        seen = self._signature()
        if seen == self._seen:
            return None
        self._seen = seen
        try:
            return read_key_file(self.path)
        except UnsafeFileError as error:
            log.warning("%s; still using the key read before", error)
            return None


class KeyRefusals:
    """Whether the edge may send a request that needs its key now (:meth:`allow`), and what
    the service said of the last one (:meth:`note_refusal`, :meth:`note_accepted`);
    thread-safe, one instance for every client of an edge (identify, detect, telemetry).

    ``use_key(key)`` gives a key read from a changed file to those clients; ``counted(code)``
    counts each refusal (the edge node sets it to its Prometheus counter). ``clock`` is the
    monotonic time."""

    def __init__(
        self,
        backoff_s: float,
        backoff_max_s: float,
        key_file: KeyFileWatch | None = None,
        use_key: Callable[[str], None] = lambda key: None,
        counted: Callable[[str], None] = lambda code: None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.backoff_s = backoff_s
        self.backoff_max_s = backoff_max_s
        self._key_file = key_file
        self._use_key = use_key
        self.counted = counted
        self._clock = clock
        self._lock = threading.Lock()
        self._code: str | None = None  # the last refusal's code while refused, else None
        self._wait_s = backoff_s
        self._until = 0.0
        self.refusals = 0

    @property
    def refused(self) -> bool:
        """Whether the service refused the key last time it was asked."""
        return self._code is not None

    def allow(self) -> bool:
        """True when a request may go: the key was not refused, or the key file changed (the
        new key is in use from now), or the backoff expired (one trial: the next one waits a
        backoff again, whoever asks)."""
        with self._lock:
            if self._key_file is not None and (key := self._key_file.changed()) is not None:
                self._use_key(key)
                if self._code is not None:
                    log.info("the key file %s changed: trying its key", self._key_file.path)
                    self._wait_s, self._until = self.backoff_s, 0.0
            if self._code is None:
                return True
            now = self._clock()
            if now < self._until:
                return False
            self._until = now + self._wait_s  # one trial per backoff period
            return True

    def note_refusal(self, error: ServiceError, context: str) -> None:
        """The service refused the key (``error``, a 401 or 403) on ``context`` (a route)."""
        with self._lock:
            self.refusals += 1
            changed = error.code != self._code
            first = self._code is None
            self._code = error.code
            now = self._clock()
            if not first:
                self._wait_s = min(self._wait_s * 2, self.backoff_max_s)
            self._until = now + self._wait_s
            wait_s = self._wait_s
        self.counted(error.code)
        if changed:
            where = f"the key file {self._key_file.path}" if self._key_file else "the key"
            log.warning(
                "the recognition service refuses this edge's key (%s: %s): no recognition "
                "until %s changes, or a retry in %.3g s (then up to every %.3g s); the missions "
                "go on without it", context, error, where, wait_s, self.backoff_max_s,
            )  # fmt: skip

    def note_accepted(self) -> None:
        """The service took the key."""
        with self._lock:
            was = self._code
            self._code, self._wait_s, self._until = None, self.backoff_s, 0.0
        if was is not None:
            log.info("the recognition service accepts this edge's key again")
