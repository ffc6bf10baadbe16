"""What is PostgreSQL's own (the test run's server): schema versions checked at open, replicas'
galleries following the change log (also after their listener's connection is killed, and
after the log was pruned past them), a database down at request time answered 503 over HTTP,
and a password never shown."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import psycopg
import pytest
from fastapi.testclient import TestClient
from waiting import within

from activeface.errors import ActivefaceError
from activeface.server.gallery.gallery import Gallery, open_store
from activeface.server.gallery.postgres import MIGRATIONS, describe
from activeface.server.gallery.store import GalleryUnavailable, StoreUnavailable

MODEL = "model-a"


def _vectors(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n, 128)).astype(np.float32)


def _named(gallery: Gallery, vector: np.ndarray) -> str | None:
    match = gallery.match(vector, MODEL)
    return match.name if match is not None else None


def test_two_galleries_on_one_database_follow_each_other(postgres_url: str) -> None:
    a, b = Gallery(open_store(postgres_url)), Gallery(open_store(postgres_url))
    vectors = _vectors(3)
    alice = a.enroll("alice", MODEL, vectors[:1])
    within(1.0, lambda: _named(b, vectors[0]) == "alice")
    bob = b.enroll("bob", MODEL, vectors[1:2])
    b.add_images(bob.id, MODEL, vectors[2:3])
    within(1.0, lambda: _named(a, vectors[2]) == "bob")
    a.delete(alice.id)
    within(1.0, lambda: _named(b, vectors[0]) == "bob")  # alice gone: bob is the nearest
    assert a.count() == b.count() == 1 and a.embedding_count() == b.embedding_count() == 2
    a.close()
    b.close()


def test_a_follower_whose_listener_was_killed_catches_up(postgres_url: str) -> None:
    a, b = Gallery(open_store(postgres_url)), Gallery(open_store(postgres_url))
    vectors = _vectors(2, seed=1)
    with psycopg.connect(postgres_url, autocommit=True) as admin:
        killed = admin.execute(
            "SELECT count(pg_terminate_backend(pid)) FROM pg_stat_activity"
            " WHERE query LIKE 'LISTEN%%' AND pid <> pg_backend_pid()"
        ).fetchone()
    assert killed is not None and killed[0] == 2  # both galleries' listeners
    a.enroll("carol", MODEL, vectors[:1])
    within(10.0, lambda: _named(b, vectors[0]) == "carol")  # by the poll, then a new listener
    b.enroll("dan", MODEL, vectors[1:2])
    within(10.0, lambda: _named(a, vectors[1]) == "dan")
    a.close()
    b.close()


def test_a_replica_behind_a_pruned_log_reloads(postgres_url: str) -> None:
    """A replica that stopped following (its index empty) while another enrolled and deleted,
    and the log was pruned past it: catching up cannot replay, so it reloads the store."""
    a = Gallery(open_store(postgres_url))
    behind = Gallery(open_store(postgres_url))
    behind._closing.set()  # its follower stops: nothing reaches its index any more
    behind.store.wake()
    assert behind._follower is not None
    behind._follower.join(timeout=5)
    vectors = _vectors(3, seed=2)
    erin = a.enroll("erin", MODEL, vectors[:1])
    a.enroll("fay", MODEL, vectors[1:2])
    a.delete(erin.id)
    with psycopg.connect(postgres_url, autocommit=True) as admin:  # a prune of every row
        admin.execute("UPDATE gallery_state SET pruned_through = last_seq")
        admin.execute("DELETE FROM gallery_changes")
    assert behind.match(vectors[1], MODEL) is None  # stale: it never heard of fay
    behind.catch_up()
    assert behind._position > 0 and _named(behind, vectors[1]) == "fay"
    assert behind.index_kind(MODEL) == "exact" and len(behind._indexes[MODEL]) == 1  # no erin
    a.close()
    behind.close()


def test_a_newer_or_foreign_schema_is_refused(postgres_url: str) -> None:
    Gallery(open_store(postgres_url)).close()  # migrated
    newer = MIGRATIONS[-1].version + 1
    with psycopg.connect(postgres_url, autocommit=True) as admin:
        admin.execute("INSERT INTO schema_migrations VALUES (%s, 'future', now())", (newer,))
    with pytest.raises(GalleryUnavailable, match=f"schema version {newer}, written by a newer"):
        open_store(postgres_url)
    with psycopg.connect(postgres_url, autocommit=True) as admin:
        admin.execute("DELETE FROM schema_migrations WHERE version = %s", (newer,))
        admin.execute("UPDATE schema_migrations SET name = 'other' WHERE version = 1")
    with pytest.raises(GalleryUnavailable, match="not an activeface gallery"):
        open_store(postgres_url)


def test_migrations_are_applied_once(postgres_url: str) -> None:
    for _ in range(2):
        Gallery(open_store(postgres_url)).close()
    with psycopg.connect(postgres_url) as admin:
        rows = admin.execute("SELECT version, name FROM schema_migrations").fetchall()
    assert rows == [(m.version, m.name) for m in MIGRATIONS]


def test_an_unreachable_database_is_one_line_without_the_password() -> None:
    url = "postgresql://alice:s3cret@127.0.0.1:1/gallery"
    with pytest.raises(GalleryUnavailable) as refused:
        open_store(url)
    message = str(refused.value)
    assert message.startswith("cannot open postgresql://alice@127.0.0.1:1/gallery: ")
    assert "s3cret" not in message and "\n" not in message
    assert describe(url) == "postgresql://alice@127.0.0.1:1/gallery"


@pytest.mark.integration  # starts a process
def test_a_database_restart_is_a_503_then_served_again() -> None:
    """While the database is down, reads and writes are StoreUnavailable (503, retryable), not
    internal errors; once it is back, the pool reconnects and the follower catches up."""
    from postgres import PostgresCluster

    with PostgresCluster() as cluster:
        url = cluster.create_database()
        gallery, other = Gallery(open_store(url)), Gallery(open_store(url))
        vectors = _vectors(2, seed=3)
        gina = gallery.enroll("gina", MODEL, vectors[:1])
        cluster.stop()
        for attempt in (
            lambda: gallery.get(gina.id),
            lambda: gallery.enroll("hal", MODEL, vectors),
        ):
            with pytest.raises(StoreUnavailable) as refused:
                attempt()
            assert refused.value.status_code == 503
        cluster.start()
        within(15.0, lambda: gallery.get(gina.id).name == "gina")
        other.enroll("hal", MODEL, vectors[1:2])
        within(15.0, lambda: _named(gallery, vectors[1]) == "hal")
        gallery.close()
        other.close()


@pytest.mark.integration  # starts a process
def test_a_database_down_at_request_time_is_a_503_over_http(tmp_path: Path) -> None:
    """StoreUnavailable is also an ActivefaceError (a command that loses its database says so in
    one line), yet over HTTP it stays the API's 503 ``gallery_unavailable``, not a 500."""
    from postgres import PostgresCluster

    from activeface.server.app import create_app
    from activeface.server.recognizer import FaceBackend
    from activeface.server.settings import ServerSettings

    release = threading.Event()

    def never_loads() -> FaceBackend:
        release.wait()
        raise RuntimeError("the gallery routes need no models")

    assert issubclass(StoreUnavailable, ActivefaceError)
    with PostgresCluster() as cluster:
        settings = ServerSettings(
            data_dir=tmp_path, api_key="a-key", gallery=cluster.create_database()
        )
        try:
            with TestClient(create_app(settings, never_loads)) as client:
                headers = {"X-API-Key": "a-key"}
                assert client.get("/v1/identities", headers=headers).status_code == 200
                cluster.stop()
                down = client.get("/v1/identities", headers=headers)
                assert down.status_code == 503, down.text
                assert down.json()["error"]["code"] == "gallery_unavailable"
                cluster.start()  # the app's gallery closes with a database to say goodbye to
        finally:
            release.set()
