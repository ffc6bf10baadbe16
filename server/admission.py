"""Admission of images to decoding and detection by their pixels, first come first served.

Memory per request grows with the pixels it decodes and detects on (the MMOD network's feature
maps: ~0.2 GB per million detection pixels). Requests therefore take a share of a pixel budget
while they are decoded and run, wait in a bounded queue while the budget is spent, and are
refused with 503 + ``Retry-After`` when the queue is full or the wait too long; small images
run side by side, large ones one or two at a time.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from activeface.server.errors import Overloaded


class PixelAdmission:
    """A pixel budget shared by the requests of one event loop (not thread-safe: loop only).

    Args:
        budget_px: pixels processed at once; a request larger than it runs alone.
        max_waiting: requests allowed to wait; one more is refused at once.
        timeout_s: a request waiting longer is refused.
    """

    def __init__(self, budget_px: int, max_waiting: int, timeout_s: float) -> None:
        self.budget_px = budget_px
        self.max_waiting = max_waiting
        self.timeout_s = timeout_s
        self.in_use_px = 0
        self._waiting: deque[tuple[int, asyncio.Future[None]]] = deque()
        self._recent_s = 1.0  # moving average of admitted requests' run time, for Retry-After

    @property
    def waiting(self) -> int:
        return len(self._waiting)

    def _retry_after_s(self) -> int:
        return max(1, math.ceil(self._recent_s * (1 + len(self._waiting)) / 2))

    def _wake(self) -> None:
        # First come first served: a small image never overtakes a large one waiting ahead.
        while self._waiting:
            pixels, future = self._waiting[0]
            if future.done():
                self._waiting.popleft()
                continue
            if self.in_use_px and self.in_use_px + pixels > self.budget_px:
                return
            self._waiting.popleft()
            self.in_use_px += pixels
            future.set_result(None)

    @asynccontextmanager
    async def admitted(self, pixels: int) -> AsyncIterator[None]:
        """Hold ``pixels`` (at most the budget) of the budget for the ``async with`` block."""
        pixels = max(1, min(pixels, self.budget_px))
        if not self._waiting and (not self.in_use_px or self.in_use_px + pixels <= self.budget_px):
            self.in_use_px += pixels
        else:
            if len(self._waiting) >= self.max_waiting:
                raise Overloaded(
                    f"{len(self._waiting)} images are waiting to be processed; retry later",
                    self._retry_after_s(),
                )
            future: asyncio.Future[None] = asyncio.get_running_loop().create_future()
            self._waiting.append((pixels, future))
            try:
                await asyncio.wait_for(asyncio.shield(future), self.timeout_s)
            except asyncio.CancelledError:  # the client left, or the server stops
                self._abandon(future, pixels)
                raise
            except TimeoutError:
                self._abandon(future, pixels)
                raise Overloaded(
                    f"an image waited {self.timeout_s:g} s to be processed; retry later",
                    self._retry_after_s(),
                ) from None
        started = time.monotonic()
        try:
            yield
        finally:
            self._recent_s = 0.8 * self._recent_s + 0.2 * (time.monotonic() - started)
            self._release(pixels)

    def _abandon(self, future: asyncio.Future[None], pixels: int) -> None:
        if future.done() and not future.cancelled():
            self._release(pixels)  # admitted just as the wait ended: give the pixels back
        else:
            future.cancel()
            self._wake()

    def _release(self, pixels: int) -> None:
        self.in_use_px -= pixels
        self._wake()
