"""``kill -9`` of the server while several clients enrol, then a restart: nothing acknowledged
is lost, nothing is half-stored, and the store is intact. On both stores: the SQLite file, and
a PostgreSQL database (the test run's server; the client process is killed, not PostgreSQL).

Writers enrol new identities (one or two real photos) and add photos to identities they own,
against a real server process; the server is killed with SIGKILL at a random moment while
requests are in flight. After each kill the store must hold no orphan rows (SQLite: and pass
``PRAGMA integrity_check``) and,
once restarted, every identity must hold exactly the embeddings of what was acknowledged, plus
at most the one request that was in flight for it (all of it, or none of it).

``ACTIVEFACE_SOAK_ROUNDS`` (default 2) sets the number of kill/restart rounds; ``make soak``
runs many.
"""

from __future__ import annotations

import os
import random
import sqlite3
import threading
import time
from collections import Counter
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import psycopg
import pytest

from activeface.process import ServerProcess
from activeface.samples import load_photo, to_jpeg, variant

pytestmark = pytest.mark.integration

ROUNDS = int(os.environ.get("ACTIVEFACE_SOAK_ROUNDS", "2"))
WRITERS = 4
ACKS_BEFORE_KILL = 6
"""Acknowledged writes per round before the kill is armed; then it comes within 0.4 s."""
ROUND_TIMEOUT_S = 120.0
SAME_EMBEDDING = 1e-4
"""One photo gives the same embedding every time (same backend, same bytes)."""


@dataclass
class Identity:
    """What the writers know of one identity (keyed by its unique name)."""

    owner: int
    acked: list[str] = field(default_factory=list)
    """Labels of the photos whose enrolment or addition was acknowledged (201/200)."""
    in_flight: list[str] | None = None
    """Labels of the request sent but not answered when the server died."""
    identity_id: str | None = None


class Ledger:
    """The writers' shared record of what they sent and what the server acknowledged."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.identities: dict[str, Identity] = {}
        self.acks_this_round = 0
        self.failures: list[str] = []
        """Answers other than the expected success: each one fails the test."""


def _server(data_dir: Path, api_key: str, gallery_url: str) -> ServerProcess:
    return ServerProcess(
        data_dir,
        extra_args=["--detector", "hog", "--gallery", gallery_url],
        env={"ACTIVEFACE_API_KEY": api_key},
    )


def _rows(gallery_url: str, sql: str) -> list[tuple[Any, ...]]:
    """A query's rows, read from the store itself (not through the server)."""
    if gallery_url.startswith("sqlite:"):
        path = gallery_url.removeprefix("sqlite:///")
        with closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as db:
            return db.execute(sql).fetchall()
    with psycopg.connect(gallery_url) as conn:
        return [tuple(row) for row in conn.execute(sql.encode()).fetchall()]


def _writer(
    index: int,
    url: str,
    api_key: str,
    photos: dict[str, bytes],
    ledger: Ledger,
    rng: random.Random,
    round_number: int,
) -> None:
    """Enrol and add photos until the server dies; never retries (a retry could double-add)."""
    labels = sorted(photos)
    number = 0
    with httpx.Client(base_url=url, timeout=60.0, headers={"X-API-Key": api_key}) as client:
        while True:
            with ledger.lock:
                mine = [
                    name
                    for name, ident in ledger.identities.items()
                    if ident.owner == index and ident.identity_id is not None
                ]
            chosen = rng.sample(labels, rng.choice([1, 2]))
            files = [("images", (f"{label}.jpg", photos[label], "image/jpeg")) for label in chosen]
            if mine and rng.random() < 0.4:
                name = rng.choice(mine)
                with ledger.lock:
                    ident = ledger.identities[name]
                    ident.in_flight = chosen
                    path = f"/v1/identities/{ident.identity_id}/images"
                request = client.build_request("POST", path, files=files)
                expected = 200
            else:
                name = f"r{round_number}-w{index}-{number}"
                number += 1
                with ledger.lock:
                    ledger.identities[name] = ident = Identity(owner=index, in_flight=chosen)
                request = client.build_request(
                    "POST", "/v1/identities", data={"name": name}, files=files
                )
                expected = 201
            try:
                response = client.send(request)
            except httpx.TransportError:
                return  # the server is gone: this request stays in flight
            with ledger.lock:
                if response.status_code != expected:
                    ledger.failures.append(f"{request.url.path}: {response.text[:300]}")
                    return
                ident.acked.extend(chosen)
                ident.in_flight = None
                ident.identity_id = str(response.json()["id"])
                ledger.acks_this_round += 1


def _reference_embeddings(gallery_url: str, photos_by_identity: dict[str, str]) -> dict[str, bytes]:
    """Label -> stored embedding bytes, from identities enrolled with one known photo each."""
    rows = _rows(
        gallery_url,
        "SELECT i.name, e.vector FROM identities i JOIN embeddings e ON e.identity_id = i.id",
    )
    return {
        photos_by_identity[name]: bytes(vector)
        for name, vector in rows
        if name in photos_by_identity
    }


def _check_store(gallery_url: str) -> dict[str, list[bytes]]:
    """Integrity, no orphan rows; identity name -> its embedding vectors."""
    if gallery_url.startswith("sqlite:"):
        assert _rows(gallery_url, "PRAGMA integrity_check") == [("ok",)]
        assert _rows(gallery_url, "PRAGMA foreign_key_check") == []
    orphans = _rows(
        gallery_url,
        "SELECT COUNT(*) FROM embeddings WHERE identity_id NOT IN (SELECT id FROM identities)",
    )
    assert orphans == [(0,)]
    vectors: dict[str, list[bytes]] = {}
    for name, vector in _rows(
        gallery_url,
        "SELECT i.name, e.vector FROM identities i LEFT JOIN embeddings e"
        " ON e.identity_id = i.id ORDER BY e.id",
    ):
        vectors.setdefault(name, [])
        if vector is not None:
            vectors[name].append(bytes(vector))
    return vectors


def _labels(vectors: list[bytes], references: dict[str, bytes]) -> Counter[str]:
    """Which reference photo each stored vector is (by distance); fails on an unknown vector."""
    found: Counter[str] = Counter()
    for blob in vectors:
        vector = np.frombuffer(blob, dtype=np.float32)
        distances = {
            label: float(np.linalg.norm(vector - np.frombuffer(ref, dtype=np.float32)))
            for label, ref in references.items()
        }
        label = min(distances, key=lambda key: distances[key])
        assert distances[label] < SAME_EMBEDDING, distances
        found[label] += 1
    return found


def _verify_and_settle(
    ledger: Ledger, stored: dict[str, list[bytes]], listed: dict[str, tuple[str, int]],
    references: dict[str, bytes],
) -> int:  # fmt: skip
    """Compare the restarted server with the ledger; fold settled in-flight requests into it.

    Returns how many in-flight requests turned out to have been committed.
    """
    committed_in_flight = 0
    for name, ident in list(ledger.identities.items()):
        acked, pending = Counter(ident.acked), Counter(ident.in_flight or [])
        if not ident.acked:
            # An enrolment that was never acknowledged: all of it stored, or none of it.
            if name not in stored:
                del ledger.identities[name]
                continue
            assert _labels(stored[name], references) == pending, name
        else:
            assert name in stored, f"acknowledged identity {name} was lost"
            labels = _labels(stored[name], references)
            assert labels in (acked, acked + pending), (name, labels, acked, pending)
        identity_id, num_images = listed[name]
        assert num_images == len(stored[name]), name
        if ident.in_flight is not None and len(stored[name]) > len(ident.acked):
            ident.acked.extend(ident.in_flight)
            committed_in_flight += 1
        ident.in_flight = None
        ident.identity_id = identity_id
    unknown = set(stored) - set(ledger.identities) - {f"ref-{label}" for label in references}
    assert not unknown, f"identities nobody enrolled: {unknown}"
    return committed_in_flight


@pytest.fixture(scope="module")
def photos() -> dict[str, bytes]:
    hopper, collins = load_photo("grace_hopper"), load_photo("eileen_collins")
    return {
        "hopper": to_jpeg(hopper),
        "hopper_variant": to_jpeg(variant(hopper)),
        "collins": to_jpeg(collins),
        "collins_variant": to_jpeg(variant(collins)),
    }


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.integration)])
def gallery_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'gallery.sqlite3'}"
    return str(request.getfixturevalue("postgres_url"))


def test_kill_during_concurrent_enrolments_loses_nothing_acknowledged(
    tmp_path: Path, api_key: str, photos: dict[str, bytes], gallery_url: str
) -> None:
    ledger = Ledger()
    rng = random.Random(20261213)
    with _server(tmp_path, api_key, gallery_url) as server:
        for label, data in photos.items():
            response = httpx.post(
                f"{server.url}/v1/identities",
                data={"name": f"ref-{label}"},
                files=[("images", (f"{label}.jpg", data, "image/jpeg"))],
                headers={"X-API-Key": api_key},
                timeout=60,
            )
            assert response.status_code == 201, response.text
    references = _reference_embeddings(gallery_url, {f"ref-{label}": label for label in photos})
    assert set(references) == set(photos)

    totals = Counter[str]()
    for round_number in range(ROUNDS):
        server = _server(tmp_path, api_key, gallery_url).start()
        ledger.acks_this_round = 0
        threads = [
            threading.Thread(
                target=_writer,
                args=(
                    i,
                    server.url,
                    api_key,
                    photos,
                    ledger,
                    random.Random(rng.random()),
                    round_number,
                ),
                daemon=True,
            )
            for i in range(WRITERS)
        ]
        for thread in threads:
            thread.start()
        deadline = time.monotonic() + ROUND_TIMEOUT_S
        while ledger.acks_this_round < ACKS_BEFORE_KILL and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(rng.uniform(0.0, 0.4))
        server.kill()
        for thread in threads:
            thread.join(timeout=70)
            assert not thread.is_alive()
        assert not ledger.failures, ledger.failures
        assert ledger.acks_this_round >= ACKS_BEFORE_KILL, "the writers made no progress"
        with ledger.lock:
            in_flight = sum(1 for ident in ledger.identities.values() if ident.in_flight)
        totals["acknowledged"] += ledger.acks_this_round
        totals["in_flight_at_kill"] += in_flight

        stored = _check_store(gallery_url)
        with _server(tmp_path, api_key, gallery_url) as restarted:
            page = httpx.get(
                f"{restarted.url}/v1/identities",
                params={"limit": 1000},
                headers={"X-API-Key": api_key},
                timeout=60,
            ).json()
            assert page["next_cursor"] is None
            listed = {item["name"]: (item["id"], item["num_images"]) for item in page["identities"]}
            assert set(listed) == set(stored)
            ready = httpx.get(f"{restarted.url}/readyz", timeout=60).json()
            assert ready["identities"] == len(listed)
        totals["committed_in_flight"] += _verify_and_settle(ledger, stored, listed, references)

    print(f"\nkill/restart rounds: {ROUNDS}, {dict(totals)}")
    assert totals["acknowledged"] >= ROUNDS * ACKS_BEFORE_KILL
