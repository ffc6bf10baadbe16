"""Telemetry shared through PostgreSQL (activeface.server.shared_telemetry), in one process:
two feeds on one database stand for two replicas. What one is given, the other's hub shows,
under the same sequence numbers; a feed started later reads back what is kept; the bounds
prune; a row it cannot read is skipped, not fatal."""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator

import psycopg
import pytest
from waiting import within

from activeface.server import schemas
from activeface.server.gallery.postgres import PostgresStore
from activeface.server.shared_telemetry import SharedTelemetry

SHOWN_WITHIN_S = 1.0


def _batch(drone: str, frame_id: int, action: str = "stay") -> schemas.TelemetryBatch:
    return schemas.TelemetryBatch(
        drone=drone,
        commands=[
            schemas.TelemetryCommand(
                stamp_s=time.time(),
                frame_id=frame_id,
                action=action,
                policy_ms=0.5 + frame_id,
                frame_to_cmd_ms=2.0,
            )
        ],
    )


@pytest.fixture
def database(postgres_url: str) -> str:
    """A fresh database with the gallery's schema (the telemetry tables are a migration)."""
    PostgresStore(postgres_url).close()
    return postgres_url


@pytest.fixture
def replicas(database: str) -> Iterator[tuple[SharedTelemetry, SharedTelemetry]]:
    a = SharedTelemetry(database, keep_s=600, rows_per_drone=100)
    b = SharedTelemetry(database, keep_s=600, rows_per_drone=100)
    try:
        yield a, b
    finally:
        a.close()
        b.close()


def _policy_ms(feed: SharedTelemetry) -> list[float]:
    series = feed.snapshot().series.get("policy_ms")
    return series.value if series else []


def test_what_one_replica_is_posted_the_other_shows_under_the_same_seq(
    replicas: tuple[SharedTelemetry, SharedTelemetry],
) -> None:
    a, b = replicas
    a.add_batch(_batch("d1", 1), b"\xff\xd8frame-one")
    b.add_batch(_batch("d2", 2), None)
    within(SHOWN_WITHIN_S, lambda: sorted(_policy_ms(b)) == [1.5, 2.5])
    within(SHOWN_WITHIN_S, lambda: sorted(_policy_ms(a)) == [1.5, 2.5])
    assert a.seq == b.seq
    assert b.frame() == b"\xff\xd8frame-one"
    assert b.snapshot().drones == {"d1": 1, "d2": 1}
    # A stream moved to the other replica resumes where it was: nothing old, nothing lost.
    seen = a.seq
    a.add_batch(_batch("d1", 3), None)
    within(SHOWN_WITHIN_S, lambda: b.seq > seen)
    assert b.snapshot(after=seen).series["policy_ms"].value == [3.5]


def test_stage_timings_of_each_replica_reach_the_other(
    replicas: tuple[SharedTelemetry, SharedTelemetry],
) -> None:
    a, b = replicas
    a.add_server_stages({"detect": 40.0, "total": 50.0})
    b.add_server_stages({"detect": 41.0, "total": 52.0})

    def totals() -> list[float]:
        series = a.snapshot().series.get("server_total_ms")
        return sorted(series.value) if series else []

    within(SHOWN_WITHIN_S, lambda: totals() == [50.0, 52.0])


def test_a_replica_started_later_reads_back_what_is_kept(database: str) -> None:
    first = SharedTelemetry(database, keep_s=600, rows_per_drone=100)
    try:
        for frame_id in range(3):
            first.add_batch(_batch("d1", frame_id), None)
    finally:
        first.close()
    later = SharedTelemetry(database, keep_s=600, rows_per_drone=100)
    try:
        within(SHOWN_WITHIN_S, lambda: _policy_ms(later) == [0.5, 1.5, 2.5])
        assert later.snapshot().last_action == "stay"
    finally:
        later.close()


def test_rows_past_the_bounds_are_pruned(database: str) -> None:
    feed = SharedTelemetry(database, keep_s=600, rows_per_drone=3)
    try:
        for frame_id in range(6):
            feed.add_batch(_batch("d1", frame_id), b"\xff\xd8" + bytes([frame_id]))
        feed.add_batch(_batch("d2", 9), None)
        with psycopg.connect(database, autocommit=True) as conn:
            conn.execute(
                "UPDATE telemetry_batches SET posted_at = now() - interval '1 hour'"
                " WHERE drone = 'd2'"
            )
            feed._prune(conn)
            kept = conn.execute(
                "SELECT drone, count(*) FROM telemetry_batches GROUP BY drone ORDER BY drone"
            ).fetchall()
            frames = conn.execute("SELECT drone, jpeg FROM telemetry_frames").fetchall()
    finally:
        feed.close()
    assert kept == [("d1", 3)]
    assert frames == [("d1", b"\xff\xd8\x05")]


def test_a_row_it_cannot_read_is_skipped_and_logged(
    replicas: tuple[SharedTelemetry, SharedTelemetry],
    database: str,
    caplog: pytest.LogCaptureFixture,
) -> None:
    a, b = replicas
    with caplog.at_level(logging.WARNING, "activeface.server.shared_telemetry"):
        with psycopg.connect(database, autocommit=True) as conn:
            conn.execute(
                "INSERT INTO telemetry_batches (drone, body, has_frame)"
                " VALUES ('d9', '{not json', false)"
            )
        a.add_batch(_batch("d1", 4), None)
        within(SHOWN_WITHIN_S, lambda: _policy_ms(b) == [4.5])
    assert any("skipped telemetry row" in record.message for record in caplog.records)
    assert "d9" not in b.snapshot().drones
