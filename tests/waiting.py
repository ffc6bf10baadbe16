"""Waiting in tests for something another process or thread does."""

from __future__ import annotations

import time
from collections.abc import Callable


def within(seconds: float, condition: Callable[[], bool], poll_s: float = 0.01) -> float:
    """Seconds until ``condition()`` held (polled every ``poll_s``); fails past ``seconds``."""
    start = time.monotonic()
    while not condition():
        elapsed = time.monotonic() - start
        assert elapsed < seconds, f"not within {seconds} s"
        time.sleep(poll_s)
    return time.monotonic() - start
