"""Where activeface keeps its data (galleries, keys) and caches (converted models, renders)."""

from __future__ import annotations

import os
from pathlib import Path

import platformdirs

APP_NAME = "activeface"


def default_data_dir() -> Path:
    """The user's data directory for activeface (``ACTIVEFACE_DATA_DIR`` wins if set)."""
    override = os.environ.get("ACTIVEFACE_DATA_DIR")
    return Path(override) if override else Path(platformdirs.user_data_dir(APP_NAME))


def default_cache_dir() -> Path:
    """The user's cache directory for activeface (``ACTIVEFACE_CACHE_DIR`` wins if set)."""
    override = os.environ.get("ACTIVEFACE_CACHE_DIR")
    return Path(override) if override else Path(platformdirs.user_cache_dir(APP_NAME))
