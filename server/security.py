"""The gallery write key: where it comes from and how requests are checked against it."""

from __future__ import annotations

import logging
import os
import secrets
from pathlib import Path

from activeface.server.errors import MissingApiKey, WrongApiKey

logger = logging.getLogger(__name__)


def load_or_create_api_key(configured: str | None, key_path: Path) -> str:
    """The configured key, else the one in ``key_path``, else a new random one saved there (0600).

    The key itself is never logged; only the path of the file that holds it.
    """
    if configured:
        return configured
    if key_path.is_file():
        key = key_path.read_text().strip()
        if key:
            logger.info("gallery API key read from %s", key_path)
            return key
    key_path.parent.mkdir(parents=True, exist_ok=True)
    key = secrets.token_urlsafe(32)
    # O_EXCL: never follow or overwrite a file that appeared meanwhile.
    fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as handle:
        handle.write(key + "\n")
    logger.warning("no ACTIVEFACE_API_KEY set: generated a gallery API key into %s", key_path)
    return key


def check_api_key(presented: str | None, expected: str) -> None:
    """Raise 401 when no key was presented, 403 when it is wrong (constant-time comparison)."""
    if not presented:
        raise MissingApiKey("gallery writes need the X-API-Key header")
    if not secrets.compare_digest(presented.encode(), expected.encode()):
        raise WrongApiKey("the X-API-Key is not valid")
