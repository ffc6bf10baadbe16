"""The edge's feed of the live dashboard: batches posted to the server's ``/v1/telemetry``.

The control loop only appends to in-memory buffers (microseconds); a background thread posts a
batch every ``period_s`` with the latest policy frame as a JPEG. Posting never blocks or fails the
loop: when the server is slow or down, batches are dropped and counted. While the service
refuses the edge's key (401/403, :mod:`.refusals`), batches are dropped without being posted.
"""

from __future__ import annotations

import base64
import io
import logging
import threading
import time
from collections import deque

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from activeface.client.http import RecognitionClient, ServiceError, ServiceUnavailable
from activeface.client.refusals import KeyRefusals, refuses_key
from activeface.protocol import RecognitionEvent
from activeface.server.schemas import TelemetryBatch, TelemetryCommand, TelemetryRecognition

log = logging.getLogger(__name__)

MAX_BUFFERED_COMMANDS = 5000
MAX_BUFFERED_RECOGNITIONS = 500
JPEG_QUALITY = 80


class TelemetryPoster:
    """Buffers what the edge did and posts it from its own thread; a context manager."""

    def __init__(
        self,
        client: RecognitionClient,
        drone: str,
        refusals: KeyRefusals | None = None,
        period_s: float = 0.5,
    ) -> None:
        self._client = client
        self._drone = drone
        self._refusals = refusals
        self._period_s = period_s
        self._lock = threading.Lock()
        self._commands: deque[TelemetryCommand] = deque(maxlen=MAX_BUFFERED_COMMANDS)
        self._recognitions: deque[TelemetryRecognition] = deque(maxlen=MAX_BUFFERED_RECOGNITIONS)
        self._frame: tuple[int, NDArray[np.uint8]] | None = None
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._run, name="telemetry", daemon=True)
        self.posted = 0
        self.failed = 0

    def command(
        self,
        frame_id: int,
        action: str,
        policy_ms: float,
        frame_to_cmd_ms: float,
        frame: NDArray[np.uint8],
    ) -> None:
        """Record one command and keep ``frame`` (H, W, 3 uint8) as the latest camera frame."""
        entry = TelemetryCommand(
            stamp_s=time.time(),
            frame_id=frame_id,
            action=action,
            policy_ms=policy_ms,
            frame_to_cmd_ms=frame_to_cmd_ms,
        )
        with self._lock:
            self._commands.append(entry)
            self._frame = (frame_id, frame)

    def recognition(self, event: RecognitionEvent) -> None:
        entry = TelemetryRecognition(
            stamp_s=time.time(),
            frame_id=event.frame_id,
            identity=event.identity,
            confidence=event.confidence,
            round_trip_ms=event.latency_ms,
            error=event.error[:500] if event.error else None,
        )
        with self._lock:
            self._recognitions.append(entry)

    def _take(self) -> TelemetryBatch | None:
        with self._lock:
            if not self._commands and not self._recognitions and self._frame is None:
                return None
            commands, self._commands = list(self._commands), deque(maxlen=MAX_BUFFERED_COMMANDS)
            recognitions = list(self._recognitions)
            self._recognitions = deque(maxlen=MAX_BUFFERED_RECOGNITIONS)
            frame, self._frame = self._frame, None
        frame_id, jpeg_b64 = (None, None) if frame is None else (frame[0], _jpeg_b64(frame[1]))
        return TelemetryBatch(
            drone=self._drone,
            commands=commands,
            recognitions=recognitions,
            frame_jpeg_b64=jpeg_b64,
            frame_id=frame_id,
        )

    def flush(self) -> None:
        """Post what is buffered now (the thread does this every ``period_s``)."""
        batch = self._take()
        if batch is None:
            return
        if self._refusals is not None and not self._refusals.allow():
            self.failed += 1  # the key is refused: the edge's log said so once
            return
        try:
            self._client.post_telemetry(batch)
            self.posted += 1
            if self._refusals is not None:
                self._refusals.note_accepted()
        except (ServiceError, ServiceUnavailable) as error:
            if self._refusals is not None and refuses_key(error):
                assert isinstance(error, ServiceError)
                self._refusals.note_refusal(error, "POST /v1/telemetry")
            self.failed += 1
            if self.failed == 1 or self.failed % 100 == 0:
                log.warning("dashboard telemetry not accepted (%d batches so far): %s",
                            self.failed, error)  # fmt: skip

    def _run(self) -> None:
        while not self._stopping.wait(self._period_s):
            self.flush()
        self.flush()

    def __enter__(self) -> TelemetryPoster:
        self._thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self._stopping.set()
        self._thread.join(timeout=5.0)


def _jpeg_b64(frame: NDArray[np.uint8]) -> str:
    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(frame)).save(buffer, format="JPEG", quality=JPEG_QUALITY)
    return base64.b64encode(buffer.getvalue()).decode("ascii")
