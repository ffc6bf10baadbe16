"""The keys file: scoped API keys, stored as SHA-256 hashes, shared by every replica.

One JSON file (``ServerSettings.keys_path``, mode 0600)::

    {"version": 1, "token_secret": "<base64url, 32 bytes>",
     "keys": [{"name": "drone-1", "scope": "recognize", "sha256": "<hex>",
               "created_at": "2025-01-01T00:00:00Z"}]}

A key is 32 random bytes (:func:`new_key`, 256 bits), so a plain SHA-256 is enough to store it:
slow hashes (bcrypt, scrypt) protect guessable passwords from a dictionary search; nobody can
enumerate 2**256 candidates, however fast each hash is. The fast hash also lets a server check
every request without a per-request cost worth measuring.

Writers (``activeface keys``) hold an ``fcntl`` lock on ``<file>.lock`` and replace the file with
``rename`` (readers see the old or the new file, never half of one). A :class:`KeyRing` stats the
file on every lookup and re-reads it when its inode, size or mtime changed: a key added, rotated
or revoked on disk counts for the next request of every server that shares the file.
"""

from __future__ import annotations

import base64
import contextlib
import datetime as dt
import fcntl
import hashlib
import json
import logging
import os
import re
import secrets
import tempfile
import threading
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal, get_args

from activeface.errors import ActivefaceError
from activeface.private import UnsafeFileError, private_dir, refuse_writable_by_others

logger = logging.getLogger(__name__)

Scope = Literal["recognize", "view", "metrics", "admin"]
"""What a key may do: ``recognize`` (identify, detect, post telemetry: an edge), ``view`` (the
dashboard and the telemetry it reads), ``metrics`` (``/metrics``: Prometheus), ``admin``
(everything, the gallery included)."""
SCOPES: tuple[Scope, ...] = get_args(Scope)

FORMAT_VERSION = 1
NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
"""A key's name: what ``keys list`` shows and ``revoke``/``rotate`` take."""


class KeysFileError(ActivefaceError):
    """The keys file cannot be read or written, or a change to it is refused."""


def allows(granted: Scope, required: Scope) -> bool:
    """Whether a key of scope ``granted`` may use a route that needs ``required``."""
    return granted == required or granted == "admin"


def new_key() -> str:
    """A fresh key: 32 random bytes, URL-safe base64 (43 characters)."""
    return secrets.token_urlsafe(32)


def hash_key(key: str) -> str:
    """The hex SHA-256 of a key: what the keys file stores (see the module docstring)."""
    return hashlib.sha256(key.encode()).hexdigest()


def _now() -> str:
    return dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


@dataclass(frozen=True)
class KeyRecord:
    """One key as stored: its name, scope, hash and creation time (ISO 8601, UTC)."""

    name: str
    scope: Scope
    sha256: str
    created_at: str

    @property
    def key_id(self) -> str:
        """A short public handle of the key (the first 16 hex digits of its hash): dashboard
        tokens name the key that made them, so revoking it ends them."""
        return self.sha256[:16]


@dataclass(frozen=True)
class KeysFile:
    """The whole keys file: the dashboard tokens' HMAC secret and the stored keys."""

    token_secret: bytes
    keys: tuple[KeyRecord, ...] = ()

    @staticmethod
    def new() -> KeysFile:
        return KeysFile(token_secret=secrets.token_bytes(32))

    def named(self, name: str) -> KeyRecord | None:
        return next((record for record in self.keys if record.name == name), None)

    def with_key(self, name: str, scope: Scope) -> tuple[KeysFile, str]:
        """A copy with a new key ``name`` (which must be free) and the key itself."""
        if not NAME_PATTERN.match(name):
            raise KeysFileError(
                f"invalid key name {name!r}: 1-64 letters, digits, '.', '_' or '-', "
                "starting with a letter or digit"
            )
        if self.named(name) is not None:
            raise KeysFileError(f"a key named {name!r} exists: rotate or revoke it")
        key = new_key()
        record = KeyRecord(name=name, scope=scope, sha256=hash_key(key), created_at=_now())
        return replace(self, keys=(*self.keys, record)), key

    def without_key(self, name: str) -> KeysFile:
        if self.named(name) is None:
            raise KeysFileError(f"no key named {name!r}")
        return replace(self, keys=tuple(r for r in self.keys if r.name != name))

    def to_json(self) -> str:
        return json.dumps(
            {
                "version": FORMAT_VERSION,
                "token_secret": base64.urlsafe_b64encode(self.token_secret).decode(),
                "keys": [vars(record) for record in self.keys],
            },
            indent=2,
        )

    @staticmethod
    def from_json(text: str) -> KeysFile:
        """Parse and check a keys file (``KeysFileError`` naming what is wrong)."""
        try:
            data = json.loads(text)
            if data.get("version") != FORMAT_VERSION:
                raise KeysFileError(f"format version {data.get('version')!r}, not {FORMAT_VERSION}")
            secret = base64.urlsafe_b64decode(data["token_secret"])
            if len(secret) < 16:
                raise KeysFileError("token_secret is shorter than 16 bytes")
            keys = tuple(_record(item) for item in data["keys"])
        except KeysFileError:
            raise
        except (ValueError, KeyError, TypeError, AttributeError) as error:
            raise KeysFileError(f"malformed: {type(error).__name__}: {error}") from None
        names = [record.name for record in keys]
        if len(set(names)) != len(names):
            raise KeysFileError("two keys have the same name")
        return KeysFile(token_secret=secret, keys=keys)


def _record(item: Any) -> KeyRecord:
    record = KeyRecord(
        name=str(item["name"]),
        scope=item["scope"],
        sha256=str(item["sha256"]),
        created_at=str(item["created_at"]),
    )
    if record.scope not in SCOPES:
        raise KeysFileError(f"key {record.name!r}: unknown scope {record.scope!r}")
    if not re.fullmatch(r"[0-9a-f]{64}", record.sha256):
        raise KeysFileError(f"key {record.name!r}: sha256 is not 64 hex digits")
    return record


def read_keys_file(path: Path) -> KeysFile | None:
    """The keys file at ``path``; None when there is none."""
    try:
        text = path.read_text("utf-8")
    except FileNotFoundError:
        return None
    except OSError as error:
        raise KeysFileError(f"cannot read the keys file {path}: {error.strerror}") from None
    try:
        return KeysFile.from_json(text)
    except KeysFileError as error:
        raise KeysFileError(f"the keys file {path}: {error}") from None


def _write_temporary(path: Path, keys: KeysFile) -> Path:
    """``keys`` in a new 0600 file next to ``path``, flushed to disk."""
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)  # mode 0600
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(keys.to_json() + "\n")
            handle.flush()
            os.fsync(handle.fileno())
    except BaseException:
        os.unlink(name)
        raise
    return Path(name)


def _sync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)  # the rename itself survives a crash
    finally:
        os.close(fd)


def ensure_keys_file(path: Path) -> KeysFile:
    """The keys file at ``path``, created (a new token secret, no keys) when there is none.

    Created with ``link``, which never replaces a file: replicas starting at once agree on the
    first one written.
    """
    found = read_keys_file(path)
    if found is not None:
        return found
    try:
        private_dir(path.parent)
        temporary = _write_temporary(path, KeysFile.new())
        try:
            os.link(temporary, path)
            _sync_dir(path.parent)
            logger.info("created the keys file %s (no keys yet)", path)
        except FileExistsError:
            pass  # another process made it meanwhile: use theirs
        finally:
            os.unlink(temporary)
    except OSError as error:
        raise KeysFileError(f"cannot create the keys file {path}: {error.strerror}") from None
    created = read_keys_file(path)
    assert created is not None
    return created


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    private_dir(path.parent)
    fd = os.open(f"{path}.lock", os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # drops the lock


def update_keys_file(path: Path, change: Callable[[KeysFile], KeysFile]) -> KeysFile:
    """Apply ``change`` to the keys file (a new one when there is none), atomically, while no
    other writer does; the file is replaced by ``rename``, so readers never see half of it."""
    try:
        with _locked(path):
            changed = change(read_keys_file(path) or KeysFile.new())
            temporary = _write_temporary(path, changed)
            os.replace(temporary, path)
            _sync_dir(path.parent)
    except OSError as error:
        raise KeysFileError(f"cannot write the keys file {path}: {error.strerror}") from None
    return changed


def _signature(stat: os.stat_result) -> tuple[int, int, int, int, int]:
    # A rename gives a new inode, so a rewrite within the mtime's granularity is still seen.
    return (stat.st_dev, stat.st_ino, stat.st_size, stat.st_mtime_ns, stat.st_ctime_ns)


class KeyRing:
    """The keys a server accepts: the keys file's, re-read when it changes, and ``fixed`` ones
    (``ACTIVEFACE_API_KEY``, the local ``api_key`` file), which hold for the process's life.

    A keys file that disappears, stops parsing or becomes writable by group or others fails
    closed: none of its keys and no token secret until it is good again (the error is logged
    once per change); fixed keys still work.
    """

    def __init__(self, path: Path, fixed: Iterable[KeyRecord] = ()) -> None:
        self.path = path
        self._fixed = tuple(fixed)
        self._lock = threading.Lock()
        self._seen: tuple[int, ...] | None = (-1,)  # not yet read
        self._file: KeysFile | None = None
        self._by_hash: dict[str, KeyRecord] = {}
        self._refresh()

    def _refresh(self) -> KeysFile | None:
        """The keys file as it is on disk now (one ``stat``; a read when it changed)."""
        with self._lock:
            try:
                seen: tuple[int, ...] | None = _signature(os.stat(self.path))
            except OSError:
                seen = None
            if seen != self._seen:
                self._seen = seen
                try:
                    if seen is not None:  # a key planted by another user is no key
                        refuse_writable_by_others(self.path, "the keys file")
                    self._file = read_keys_file(self.path) if seen is not None else None
                    if seen is None:
                        logger.error("the keys file %s is gone: only fixed keys work", self.path)
                except (KeysFileError, UnsafeFileError) as error:
                    logger.error("%s: only fixed keys work until it is fixed", error)
                    self._file = None
                stored = self._file.keys if self._file is not None else ()
                self._by_hash = {record.sha256: record for record in (*stored, *self._fixed)}
            return self._file

    def find(self, presented: str) -> KeyRecord | None:
        """The record of the key ``presented``, or None for a key nobody holds (any more).

        A dict lookup by the hash: its timing tells nothing of a stored key, since an attacker
        controls only the preimage of what is compared.
        """
        self._refresh()
        return self._by_hash.get(hash_key(presented))

    def find_id(self, key_id: str) -> KeyRecord | None:
        """The record of the key with this :attr:`KeyRecord.key_id`, if it still exists."""
        self._refresh()
        return next((r for r in self._by_hash.values() if r.key_id == key_id), None)

    def token_secret(self) -> bytes | None:
        """The dashboard tokens' HMAC secret (None while the keys file is missing or broken)."""
        keys_file = self._refresh()
        return keys_file.token_secret if keys_file is not None else None
