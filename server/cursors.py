"""Paging cursors of ``GET /v1/identities``: the gallery's page key, HMAC-signed.

A gallery cursor (:func:`activeface.server.gallery.store.encode_cursor`) is a readable position
in the listing; on its own anyone could write one, and a forged cursor would be taken as a
position the service never handed out. Over HTTP the cursor is ``<gallery cursor>.<signature>``:
an HMAC-SHA256 of it with a key derived from the keys file's ``token_secret``, so every replica
that shares the keys file accepts the others' cursors, and a cursor not handed out (forged,
edited, or of another service) is ``400 invalid_cursor`` (docs/api.md, Paging).

While the keys file is unreadable (no token secret) a process-local secret signs instead: a
listing still pages, and its cursors hold on that process only until the file is good again.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import secrets

from activeface.server.gallery.store import InvalidCursor
from activeface.server.keys import KeyRing

#: Keeps cursor signatures apart from the dashboard tokens signed with the same secret.
_PURPOSE = b"activeface gallery cursor v1"
_FALLBACK_SECRET = secrets.token_bytes(32)


def cursor_key(ring: KeyRing) -> bytes:
    """The signing key of cursors: derived from the keys file's token secret (see above)."""
    secret = ring.token_secret() or _FALLBACK_SECRET
    return hmac.new(secret, _PURPOSE, hashlib.sha256).digest()


def _signature(key: bytes, cursor: str) -> str:
    digest = hmac.new(key, cursor.encode(), hashlib.sha256).digest()
    return base64.urlsafe_b64encode(digest).decode().rstrip("=")


def sign_cursor(key: bytes, cursor: str) -> str:
    """The cursor handed out for the gallery cursor ``cursor``."""
    return f"{cursor}.{_signature(key, cursor)}"


def verify_cursor(key: bytes, text: str) -> str:
    """The gallery cursor of a cursor :func:`sign_cursor` made; InvalidCursor for any other."""
    cursor, _, signature = text.rpartition(".")
    if not cursor or not hmac.compare_digest(_signature(key, cursor), signature):
        raise InvalidCursor(f"not a cursor of this listing: {text[:64]!r}")
    return cursor
