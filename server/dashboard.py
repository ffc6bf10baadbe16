"""The live dashboard: ``/dashboard`` (one page, bundled assets) and its data, ``/v1/telemetry``.

Edge processes post what they did (commands with policy and frame -> command latency,
recognitions with their round trip, the latest camera frame) to ``POST /v1/telemetry``; the
service adds its own pipeline stage timings. The page reads ``GET /v1/telemetry/stream`` (Server-
Sent Events of :class:`TelemetrySnapshot` deltas). Everything is kept in memory, bounded: the
dashboard shows the last minutes, Prometheus keeps the history. Over a PostgreSQL gallery the
replicas share it (:mod:`activeface.server.shared_telemetry`): whichever replica an edge posts
to, every replica's dashboard shows it, and a restarted replica reads back the last minutes.
The routes are in :mod:`activeface.server.routes.dashboard`; who may read them,
:mod:`activeface.server.security` (a browser holds no key: it opens a link token once and then
keeps a session cookie).
"""

from __future__ import annotations

import base64
import binascii
import io
import threading
import time
from collections import deque
from importlib import resources
from typing import Protocol

from PIL import Image, UnidentifiedImageError
from pydantic import BaseModel, Field

from activeface.server import schemas
from activeface.server.errors import ApiError, UndecodableImage

MAX_POINTS = 20_000
"""Points kept over all series (about 30 minutes of one edge at 10 frames/s)."""

STREAM_PERIOD_S = 0.5
"""Seconds between two looks of the event stream for new points."""
KEEPALIVE_S = 15.0
"""Seconds of silence after which the event stream sends a comment (proxies drop idle ones)."""


class DashboardToken(BaseModel):
    """A dashboard link: open ``path`` on this server (once the browser has it, the cookie
    takes over) before ``expires_at``."""

    token: str = Field(description="The link token (also in `path`).")
    path: str = Field(description="`/dashboard?token=...`: relative to the server's URL.")
    expires_at: int = Field(description="When the link stops working (Unix seconds).")


class NoFrame(ApiError):
    status_code = 404
    code = "no_frame"


class TelemetryFeed(Protocol):
    """What the routes feed and read: a :class:`TelemetryHub` (one process), or
    :class:`~activeface.server.shared_telemetry.SharedTelemetry` (replicas)."""

    def add_batch(self, batch: schemas.TelemetryBatch, frame_jpeg: bytes | None) -> None: ...

    def add_server_stages(self, timing_ms: dict[str, float]) -> None: ...

    def snapshot(self, after: int = 0) -> schemas.TelemetrySnapshot: ...

    @property
    def seq(self) -> int: ...

    def frame(self) -> bytes | None: ...

    def close(self) -> None: ...


class TelemetryHub:
    """Recent live numbers, safe to feed from request handlers and worker threads at once.

    Every point gets a sequence number so a reader asks only for what is newer than it has:
    the hub's own count, or (``seq=``) the id of the shared row it came from, which every
    point of that row gets.
    """

    def __init__(self, max_points: int = MAX_POINTS) -> None:
        self._lock = threading.Lock()
        self._seq = 0
        self._points: deque[tuple[int, str, float, float]] = deque(maxlen=max_points)
        self._drones: dict[str, int] = {}
        self._last_action: str | None = None
        self._last_recognition: schemas.TelemetryRecognition | None = None
        self._frame_jpeg: bytes | None = None
        self._frame_seq: int | None = None

    def _next_seq(self, seq: int | None) -> None:
        self._seq = self._seq + 1 if seq is None else max(self._seq, seq)

    def _add(self, series: str, stamp_s: float, value: float) -> None:
        self._points.append((self._seq, series, stamp_s, value))

    def add_batch(
        self, batch: schemas.TelemetryBatch, frame_jpeg: bytes | None, seq: int | None = None
    ) -> None:
        with self._lock:
            self._next_seq(seq)
            for command in batch.commands:
                self._add("policy_ms", command.stamp_s, command.policy_ms)
                self._add("frame_to_cmd_ms", command.stamp_s, command.frame_to_cmd_ms)
                self._last_action = command.action
            for recognition in batch.recognitions:
                self._add("recognition_ms", recognition.stamp_s, recognition.round_trip_ms)
                self._last_recognition = recognition
            self._drones[batch.drone] = self._drones.get(batch.drone, 0) + len(batch.commands)
            if frame_jpeg is not None:
                self._frame_jpeg = frame_jpeg
                self._frame_seq = self._seq

    def add_server_stages(
        self, timing_ms: dict[str, float], stamp_s: float | None = None, seq: int | None = None
    ) -> None:
        """One request's pipeline stage timings (decode, detect, embed, match, total), ended
        at ``stamp_s`` (s since the epoch; None: now)."""
        stamp_s = time.time() if stamp_s is None else stamp_s
        with self._lock:
            self._next_seq(seq)
            for stage, ms in timing_ms.items():
                self._add(f"server_{stage}_ms", stamp_s, ms)

    def snapshot(self, after: int = 0) -> schemas.TelemetrySnapshot:
        with self._lock:
            series: dict[str, schemas.TelemetrySeries] = {}
            for seq, name, stamp_s, value in self._points:
                if seq <= after:
                    continue
                entry = series.setdefault(name, schemas.TelemetrySeries(stamp_s=[], value=[]))
                entry.stamp_s.append(stamp_s)
                entry.value.append(value)
            return schemas.TelemetrySnapshot(
                seq=self._seq,
                series=series,
                drones=dict(self._drones),
                last_action=self._last_action,
                last_recognition=self._last_recognition,
                frame_seq=self._frame_seq,
            )

    @property
    def seq(self) -> int:
        with self._lock:
            return self._seq

    def frame(self) -> bytes | None:
        with self._lock:
            return self._frame_jpeg

    def close(self) -> None:
        """Nothing to release: the hub is memory only."""


def decode_frame(frame_jpeg_b64: str) -> bytes:
    """The JPEG bytes of a posted frame, checked to be a decodable JPEG (422 otherwise)."""
    try:
        data = base64.b64decode(frame_jpeg_b64, validate=True)
        with Image.open(io.BytesIO(data)) as image:
            if image.format != "JPEG":
                raise UndecodableImage(f"the frame is {image.format}, not JPEG")
            image.verify()
    except (binascii.Error, ValueError, UnidentifiedImageError, OSError) as error:
        raise UndecodableImage(f"frame_jpeg_b64 is not a base64 JPEG: {error}") from None
    return data


def asset(name: str) -> str:
    """A bundled file of the page (``static/NAME``), as text."""
    return (resources.files("activeface.server") / "static" / name).read_text("utf-8")
