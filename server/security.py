"""Who may do what: the keys a server accepts, the check of a request's key against a route's
scope, and the dashboard's signed tokens.

Keys come from the keys file (:mod:`activeface.server.keys`) and two fixed admin keys:
``ACTIVEFACE_API_KEY``, else the local ``<data_dir>/api_key`` file (generated where a local user
needs one). The dashboard, opened in a browser that holds no key, gets a short-lived link token
(``POST /v1/dashboard/tokens``), exchanged for a session cookie; both are HMAC-signed with the
keys file's ``token_secret``, so any replica that shares the file verifies them.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import logging
import os
import re
import secrets
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from activeface.private import (
    create_private_file,
    private_dir,
    read_key_file,
    refuse_writable_by_others,
)
from activeface.server.errors import (
    ExpiredToken,
    InsufficientScope,
    MissingApiKey,
    WrongApiKey,
    WrongToken,
)
from activeface.server.keys import KeyRecord, KeyRing, Scope, allows, ensure_keys_file, hash_key

logger = logging.getLogger(__name__)

ENV_KEY_NAME = "env:ACTIVEFACE_API_KEY"
FILE_KEY_NAME = "file:api_key"
"""The names of the fixed admin keys (``:`` keeps them apart from names in the keys file)."""


def _fixed_key(name: str, key: str) -> KeyRecord:
    return KeyRecord(name=name, scope="admin", sha256=hash_key(key), created_at="")


def _bootstrap_key(key_path: Path, needed: bool) -> str | None:
    """The local admin key in ``key_path``; a new random one saved there (0600) when there is
    none and ``needed``. The key itself is never logged; only the path of its file. A file that
    group or others may write is refused (UnsafeFileError): anyone could have put a key there."""
    if key_path.exists() or key_path.is_symlink():  # a dangling link is refused as well
        refuse_writable_by_others(key_path, "the admin key file")
        key = read_key_file(key_path, "the admin key file")  # empty or unreadable: one line
        logger.info("admin API key read from %s", key_path)
        return key
    if not needed:
        return None
    private_dir(key_path.parent)
    key = secrets.token_urlsafe(32)
    # O_EXCL: never follow or overwrite a file that appeared meanwhile.
    with os.fdopen(create_private_file(key_path), "w") as handle:
        handle.write(key + "\n")
    logger.warning(
        "no ACTIVEFACE_API_KEY and no admin key: generated an admin key into %s", key_path
    )
    return key


def load_key_ring(configured: str | None, keys_path: Path, key_path: Path) -> KeyRing:
    """The server's keys: the keys file (created when absent) and one fixed admin key.

    The fixed key is ``configured`` (``ACTIVEFACE_API_KEY``); without it, the one in
    ``key_path``, generated only when the keys file holds no admin key either (a deployment that
    manages its keys with ``activeface keys`` gets no plain key on disk).

    A keys file or key file that group or others may write stops the start (UnsafeFileError,
    one line): another local user could have planted an admin key, or read the token secret.
    """
    stored = ensure_keys_file(keys_path)
    refuse_writable_by_others(keys_path, "the keys file")
    if configured:
        return KeyRing(keys_path, [_fixed_key(ENV_KEY_NAME, configured)])
    has_admin = any(record.scope == "admin" for record in stored.keys)
    local = _bootstrap_key(key_path, needed=not has_admin)
    return KeyRing(keys_path, [_fixed_key(FILE_KEY_NAME, local)] if local else [])


RefusalReason = Literal["missing", "wrong", "scope", "expired"]
"""The label of a refusal in ``activeface_auth_refusals_total``."""


def authenticate(ring: KeyRing, presented: str | None, required: Scope) -> KeyRecord:
    """The key ``presented`` if it may use a route that needs ``required``: else 401 without a
    key, 403 for a key nobody holds (a revoked one included), 403 for a key of another scope."""
    if not presented:
        raise MissingApiKey(f"this route needs a key of scope {required!r} (X-API-Key header)")
    record = ring.find(presented)
    if record is None:
        raise WrongApiKey("the API key is not valid")
    if not allows(record.scope, required):
        raise InsufficientScope(
            f"a key of scope {record.scope!r} cannot use this route; it needs {required!r}"
        )
    return record


# -- dashboard tokens ---------------------------------------------------------------------------

TokenKind = Literal["link", "session"]
"""``link``: in the URL ``/dashboard?token=...``, minutes long; ``session``: the cookie's value."""

_TOKEN = re.compile(r"^(link|session)\.([0-9a-f]{16})\.([0-9]{1,12})\.([A-Za-z0-9_-]{43})$")


def _sign(secret: bytes, payload: str) -> str:
    digest = hmac.new(secret, payload.encode(), hashlib.sha256).digest()
    return base64.urlsafe_b64encode(digest).decode().rstrip("=")


@dataclass(frozen=True)
class Token:
    """A minted token: its text and when it expires (Unix seconds)."""

    text: str
    expires_at: int


def mint_token(ring: KeyRing, kind: TokenKind, minted_by: KeyRecord, ttl_s: int) -> Token:
    """A ``kind`` token of the key ``minted_by``, valid ``ttl_s`` seconds:
    ``kind.key_id.expires.signature``. Revoking that key ends it (:func:`verify_token`)."""
    secret = ring.token_secret()
    if secret is None:
        raise WrongToken("the server's keys file is unreadable: no dashboard tokens now")
    expires_at = int(time.time()) + ttl_s
    payload = f"{kind}.{minted_by.key_id}.{expires_at}"
    return Token(text=f"{payload}.{_sign(secret, payload)}", expires_at=expires_at)


def verify_token(ring: KeyRing, kind: TokenKind, text: str) -> KeyRecord:
    """The key that minted the ``kind`` token ``text``: 403 ``wrong_token`` for a tampered or
    foreign token or one whose key was revoked, 401 ``expired_token`` past its expiry."""
    match = _TOKEN.match(text)
    secret = ring.token_secret()
    if match is None or match.group(1) != kind or secret is None:
        raise WrongToken(f"not a valid dashboard {kind} token")
    payload = text.rsplit(".", 1)[0]
    if not hmac.compare_digest(_sign(secret, payload), match.group(4)):
        raise WrongToken(f"not a valid dashboard {kind} token")
    if int(match.group(3)) <= time.time():
        raise ExpiredToken(f"the dashboard {kind} has expired: ask for a new link")
    record = ring.find_id(match.group(2))
    if record is None or not allows(record.scope, "view"):
        raise WrongToken(f"the key that made this dashboard {kind} was revoked")
    return record


# -- access logs --------------------------------------------------------------------------------

_SECRET_QUERY = re.compile(r"([?&](?:token|api_key|key)=)[^&\s]+", re.IGNORECASE)


class RedactTokens(logging.Filter):
    """Replaces the values of ``token=`` (a link token in a log is a dashboard for whoever
    reads it, for minutes) and of ``api_key=``/``key=`` (a client's mistake: keys are never
    read from URLs, and must not reach a log from one) in uvicorn's access log lines."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple):
            record.args = tuple(
                _SECRET_QUERY.sub(r"\1<redacted>", arg) if isinstance(arg, str) else arg
                for arg in record.args
            )
        return True
