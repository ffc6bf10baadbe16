"""Telemetry shared by the replicas of one PostgreSQL gallery.

An edge posts its telemetry to whichever replica the proxy picks; every replica's dashboard
shows every edge. A posted batch becomes a row of ``telemetry_batches`` and the drone's latest
frame a row of ``telemetry_frames``; the commit notifies :data:`CHANNEL`, and each replica's
relay thread applies the new rows, in id order, to its own :class:`TelemetryHub`. A row's id is
the dashboard's sequence number on every replica, so a browser's stream resumes on another
replica (``?after=``) where it left off. Each replica's own pipeline stage timings are buffered
and written as one row every :data:`STAGES_FLUSH_S`.

Writers take one advisory lock around their insert, so ids commit in id order: a relay that has
applied id ``n`` never later finds a smaller id committed.

What is kept: rows older than ``keep_s`` go, and so do a drone's rows beyond ``rows_per_drone``
(one frame per drone). A replica that starts (or restarts) reads the last rows kept, so its
dashboard is not blank while the edges keep flying. The table is created by the gallery's
migrations (:mod:`activeface.server.gallery.postgres`).
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import psycopg
from pydantic import BaseModel, Field

from activeface.server import schemas
from activeface.server.dashboard import TelemetryHub
from activeface.server.gallery.postgres import CONNECT_TIMEOUT_S, STATEMENT_TIMEOUT_MS
from activeface.server.gallery.store import StoreUnavailable

log = logging.getLogger(__name__)

#: The channel a telemetry commit notifies.
CHANNEL = "activeface_telemetry"

#: The relay reads the table at least this often, notified or not.
RELAY_POLL_S = 0.25

#: Rows one relay read applies at most (then it reads again).
ROWS_PER_READ = 1_000

#: Rows a starting replica reads back (the newest), before it follows new ones.
BACKLOG_ROWS = 2_000

#: How often a replica writes its buffered stage timings, and how many it buffers at most
#: (beyond that, while the database is away, the oldest are dropped).
STAGES_FLUSH_S = 0.25
MAX_BUFFERED_STAGES = 10_000

#: How often a replica deletes what is past the bounds.
PRUNE_EVERY_S = 30.0

#: After a failure (the database away), the relay waits this long, doubling up to the max.
RETRY_S = 0.2
RETRY_MAX_S = 5.0

# pg_advisory_xact_lock key of telemetry writes ("aftl").
_WRITE_LOCK = 0x6166746C


class StageSample(BaseModel):
    """One request's pipeline stage timings (ms), stamped with when it ended."""

    stamp_s: float
    timing_ms: dict[str, float]


class StageRow(BaseModel):
    """A ``telemetry_batches`` row of one replica's stage timings (its ``drone`` is NULL)."""

    samples: list[StageSample] = Field(default_factory=list)


class SharedTelemetry:
    """The :class:`~activeface.server.dashboard.TelemetryFeed` of a replica over PostgreSQL.

    ``add_batch`` writes (the caller's thread: a route runs it in the thread pool) and raises
    :class:`StoreUnavailable` (503) when the database is away; ``add_server_stages`` only
    buffers. Reads (``snapshot``, ``seq``, ``frame``) come from the local hub, which one relay
    thread fills from the table.
    """

    def __init__(
        self,
        url: str,
        *,
        keep_s: float,
        rows_per_drone: int,
        hub: TelemetryHub | None = None,
    ) -> None:
        self.hub = hub or TelemetryHub()
        self._url = url
        self._keep_s = keep_s
        self._rows_per_drone = rows_per_drone
        self._closing = threading.Event()
        self._stages_lock = threading.Lock()
        self._stages: list[StageSample] = []
        self._applied = 0  # the id of the last row the hub holds; the relay thread's
        self._writer = self._connect()
        self._writer_lock = threading.Lock()
        self._relay = threading.Thread(target=self._run, name="telemetry-relay", daemon=True)
        self._relay.start()

    def _connect(self) -> psycopg.Connection[Any]:
        return psycopg.connect(
            self._url,
            autocommit=True,
            connect_timeout=CONNECT_TIMEOUT_S,
            options=f"-c statement_timeout={STATEMENT_TIMEOUT_MS}",
        )

    # -- the feed ---------------------------------------------------------------------------

    def add_batch(self, batch: schemas.TelemetryBatch, frame_jpeg: bytes | None) -> None:
        body = batch.model_dump_json(exclude={"frame_jpeg_b64"})
        self._insert(batch.drone, body, frame_jpeg)

    def add_server_stages(self, timing_ms: dict[str, float]) -> None:
        with self._stages_lock:
            self._stages.append(StageSample(stamp_s=time.time(), timing_ms=timing_ms))
            del self._stages[:-MAX_BUFFERED_STAGES]

    def snapshot(self, after: int = 0) -> schemas.TelemetrySnapshot:
        return self.hub.snapshot(after)

    @property
    def seq(self) -> int:
        return self.hub.seq

    def frame(self) -> bytes | None:
        return self.hub.frame()

    def close(self) -> None:
        if self._closing.is_set():  # closed already (an app's lifespan may run twice)
            return
        self._closing.set()
        self._relay.join(timeout=RETRY_MAX_S + CONNECT_TIMEOUT_S)
        self._flush_stages()
        with self._writer_lock:
            self._writer.close()

    # -- writing ----------------------------------------------------------------------------

    def _insert(self, drone: str | None, body: str, frame_jpeg: bytes | None) -> None:
        """One row (and the drone's frame), ids in commit order (see the module docstring)."""
        with self._writer_lock:
            try:
                if self._writer.closed or self._writer.broken:
                    self._writer = self._connect()
                with self._writer.transaction():
                    self._writer.execute("SELECT pg_advisory_xact_lock(%s)", (_WRITE_LOCK,))
                    row = self._writer.execute(
                        "INSERT INTO telemetry_batches (drone, body, has_frame)"
                        " VALUES (%s, %s, %s) RETURNING id",
                        (drone, body, frame_jpeg is not None),
                    ).fetchone()
                    assert row is not None
                    if frame_jpeg is not None:
                        self._writer.execute(
                            "INSERT INTO telemetry_frames (drone, id, jpeg) VALUES (%s, %s, %s)"
                            " ON CONFLICT (drone) DO UPDATE SET id = excluded.id,"
                            " jpeg = excluded.jpeg",
                            (drone, row[0], frame_jpeg),
                        )
                    self._writer.execute("SELECT pg_notify(%s, '')", (CHANNEL,))
            except psycopg.OperationalError as error:
                first_line = str(error).strip().splitlines()[0] if str(error).strip() else ""
                raise StoreUnavailable(
                    f"the telemetry database is unavailable ({first_line or 'no connection'})"
                ) from None

    def _flush_stages(self) -> None:
        with self._stages_lock:
            samples, self._stages = self._stages, []
        if not samples:
            return
        try:
            self._insert(None, StageRow(samples=samples).model_dump_json(), None)
        except StoreUnavailable:
            with self._stages_lock:  # kept for the next flush, within the bound
                self._stages[:0] = samples
                del self._stages[:-MAX_BUFFERED_STAGES]
            raise

    def _prune(self, conn: psycopg.Connection[Any]) -> None:
        with conn.transaction():
            conn.execute(
                "DELETE FROM telemetry_batches WHERE posted_at < now() - make_interval(secs => %s)",
                (self._keep_s,),
            )
            conn.execute(
                "DELETE FROM telemetry_batches b USING (SELECT id, row_number() OVER"
                " (PARTITION BY drone ORDER BY id DESC) AS newer FROM telemetry_batches"
                " WHERE drone IS NOT NULL) r WHERE b.id = r.id AND r.newer > %s",
                (self._rows_per_drone,),
            )
            conn.execute(
                "DELETE FROM telemetry_frames f WHERE NOT EXISTS"
                " (SELECT 1 FROM telemetry_batches b WHERE b.drone = f.drone)"
            )

    # -- the relay thread -------------------------------------------------------------------

    def _run(self) -> None:
        """Read back the newest rows, then follow: wait for a notification (or the poll),
        apply what is new, flush the stage buffer, prune now and then. A failure is logged
        and retried with back-off; the rows missed meanwhile are still in the table."""
        retry_s = RETRY_S
        listener: psycopg.Connection[Any] | None = None
        pruned_at = 0.0
        while not self._closing.is_set():
            try:
                if listener is None:
                    listener = self._connect()
                    listener.execute(f"LISTEN {CHANNEL}")
                    if self._applied == 0:
                        self._read_backlog(listener)
                self._apply_new(listener)
                self._flush_stages()
                if time.monotonic() - pruned_at > PRUNE_EVERY_S:
                    self._prune(listener)
                    pruned_at = time.monotonic()
                for _ in listener.notifies(timeout=RELAY_POLL_S, stop_after=1):
                    pass
                retry_s = RETRY_S
            except (psycopg.Error, StoreUnavailable) as error:
                log.warning("following the shared telemetry failed (%s); retrying", error)
                if listener is not None:
                    listener.close()
                    listener = None
                self._closing.wait(retry_s)
                retry_s = min(retry_s * 2, RETRY_MAX_S)
        if listener is not None:
            listener.close()

    def _read_backlog(self, conn: psycopg.Connection[Any]) -> None:
        row = conn.execute("SELECT coalesce(max(id), 0) FROM telemetry_batches").fetchone()
        assert row is not None
        self._applied = max(0, int(row[0]) - BACKLOG_ROWS)

    def _apply_new(self, conn: psycopg.Connection[Any]) -> None:
        while not self._closing.is_set():
            rows = conn.execute(
                "SELECT b.id, b.drone, b.body, f.jpeg FROM telemetry_batches b"
                " LEFT JOIN telemetry_frames f ON b.has_frame AND f.drone = b.drone"
                " AND f.id = b.id WHERE b.id > %s ORDER BY b.id LIMIT %s",
                (self._applied, ROWS_PER_READ),
            ).fetchall()
            for row_id, drone, body, jpeg in rows:
                self._apply(int(row_id), drone, body, jpeg)
                self._applied = int(row_id)
            if len(rows) < ROWS_PER_READ:
                return

    def _apply(self, row_id: int, drone: str | None, body: str, jpeg: bytes | None) -> None:
        """One row into the hub; a row this version cannot read is logged and skipped."""
        try:
            if drone is None:
                for sample in StageRow.model_validate_json(body).samples:
                    self.hub.add_server_stages(sample.timing_ms, sample.stamp_s, seq=row_id)
            else:
                batch = schemas.TelemetryBatch.model_validate_json(body)
                self.hub.add_batch(batch, jpeg, seq=row_id)
        except ValueError as error:
            log.warning("skipped telemetry row %d: %s", row_id, error)
