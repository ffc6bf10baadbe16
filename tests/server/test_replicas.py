"""Replicas of the service on one PostgreSQL gallery (real ``activeface server`` processes, the
test run's PostgreSQL): what one acknowledges, the others use within a second; a replica
restarted while another writes catches up from the change log; a bad gallery URL is one line.
"""

from __future__ import annotations

import json
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from waiting import within

from activeface.process import ServerProcess, python_argv
from activeface.samples import load_photo, to_jpeg, variant

pytestmark = pytest.mark.integration

PROPAGATION_S = 1.0
"""How soon another replica must act on an acknowledged enrolment or deletion."""


def _replica(data_dir: Path, gallery_url: str, api_key: str) -> ServerProcess:
    return ServerProcess(
        data_dir,
        extra_args=["--detector", "hog", "--gallery", gallery_url],
        env={"ACTIVEFACE_API_KEY": api_key},
    )


def _named(client: httpx.Client, jpeg: bytes) -> str | None:
    response = client.post("/v1/identify", content=jpeg, headers={"Content-Type": "image/jpeg"})
    assert response.status_code == 200, response.text
    faces = response.json()["faces"]
    assert faces, "the face should be detected"
    name: str | None = faces[0]["identity"]
    return name


@pytest.fixture
def photos() -> dict[str, bytes]:
    hopper = load_photo("grace_hopper")
    return {"enrol": to_jpeg(hopper), "query": to_jpeg(variant(hopper))}


@pytest.fixture
def two_replicas(
    tmp_path: Path, postgres_url: str, api_key: str
) -> Iterator[tuple[httpx.Client, httpx.Client]]:
    headers = {"X-API-Key": api_key}
    with (
        _replica(tmp_path / "a", postgres_url, api_key) as a,
        _replica(tmp_path / "b", postgres_url, api_key) as b,
        httpx.Client(base_url=a.url, headers=headers, timeout=60) as client_a,
        httpx.Client(base_url=b.url, headers=headers, timeout=60) as client_b,
    ):
        yield client_a, client_b


def test_what_one_replica_acknowledges_the_other_uses_within_a_second(
    two_replicas: tuple[httpx.Client, httpx.Client], photos: dict[str, bytes]
) -> None:
    a, b = two_replicas
    assert _named(b, photos["query"]) is None
    enrolled = a.post(
        "/v1/identities",
        data={"name": "grace_hopper"},
        files=[("images", ("h.jpg", photos["enrol"], "image/jpeg"))],
    )
    assert enrolled.status_code == 201, enrolled.text
    seen_s = within(PROPAGATION_S, lambda: _named(b, photos["query"]) == "grace_hopper")
    assert b.get(f"/v1/identities/{enrolled.json()['id']}").json()["name"] == "grace_hopper"

    assert b.delete(f"/v1/identities/{enrolled.json()['id']}").status_code == 204
    gone_s = within(PROPAGATION_S, lambda: _named(a, photos["query"]) is None)
    assert a.get(f"/v1/identities/{enrolled.json()['id']}").status_code == 404
    print(f"\nenrolment seen by the other replica in {seen_s:.3f} s, deletion in {gone_s:.3f} s")


def test_a_replica_restarted_during_writes_catches_up(
    tmp_path: Path, postgres_url: str, api_key: str, photos: dict[str, bytes]
) -> None:
    """Replica B is stopped and started again while A enrols and deletes; once B is ready it
    names every identity A kept and none that A deleted, and agrees with A on the listing."""
    headers = {"X-API-Key": api_key}
    acknowledged: list[str] = []
    deleted: list[str] = []
    stop = threading.Event()
    with _replica(tmp_path / "a", postgres_url, api_key) as a:
        replica_b = _replica(tmp_path / "b", postgres_url, api_key).start()

        def write() -> None:
            with httpx.Client(base_url=a.url, headers=headers, timeout=60) as client:
                number = 0
                while not stop.is_set():
                    response = client.post(
                        "/v1/identities",
                        data={"name": f"writer {number}"},
                        files=[("images", ("h.jpg", photos["enrol"], "image/jpeg"))],
                    )
                    assert response.status_code == 201, response.text
                    acknowledged.append(response.json()["id"])
                    if number % 3 == 0:
                        assert (
                            client.delete(f"/v1/identities/{acknowledged[-1]}").status_code == 204
                        )
                        deleted.append(acknowledged[-1])
                    number += 1

        writer = threading.Thread(target=write, daemon=True)
        writer.start()
        within(60, lambda: len(acknowledged) >= 3)
        replica_b.stop()
        within(60, lambda: len(acknowledged) >= 8)
        with replica_b as b, httpx.Client(base_url=b.url, headers=headers) as client_b:
            within(60, lambda: len(acknowledged) >= 12)  # and writes go on meanwhile
            stop.set()
            writer.join(timeout=60)
            kept = set(acknowledged) - set(deleted)
            for replica in (a.url, b.url):
                listed = httpx.get(
                    f"{replica}/v1/identities", headers=headers, params={"limit": 1000}
                ).json()["identities"]
                assert {item["id"] for item in listed} == kept
            assert client_b.get("/readyz").json()["identities"] == len(kept)
            for identity_id in deleted[-3:]:
                assert client_b.get(f"/v1/identities/{identity_id}").status_code == 404
            # Every kept identity has the same face: B names one of them, never a deleted one.
            response = client_b.post(
                "/v1/identify", content=photos["query"], headers={"Content-Type": "image/jpeg"}
            )
            assert response.json()["faces"][0]["identity_id"] in kept


def _telemetry(drone: str, policy_ms: float) -> dict[str, object]:
    command = {"stamp_s": time.time(), "frame_id": 1, "action": "stay",
               "policy_ms": policy_ms, "frame_to_cmd_ms": 2.0}  # fmt: skip
    return {"drone": drone, "commands": [command]}


def test_telemetry_posted_to_one_replica_streams_from_the_other_and_outlives_a_restart(
    tmp_path: Path, postgres_url: str, api_key: str
) -> None:
    """An edge posts to A; B's dashboard stream shows it within a second. A stopped: B's view
    keeps it, and B still takes posts; A started again reads back what both were given."""
    headers = {"X-API-Key": api_key}
    replica_a = _replica(tmp_path / "a", postgres_url, api_key)
    with (
        replica_a,
        _replica(tmp_path / "b", postgres_url, api_key) as b,
        httpx.Client(base_url=b.url, headers=headers, timeout=10) as client_b,
    ):
        start = client_b.get("/v1/telemetry").json()["seq"]
        with client_b.stream("GET", "/v1/telemetry/stream", params={"after": start}) as stream:
            events = (json.loads(line[6:]) for line in stream.iter_lines() if line[:6] == "data: ")
            assert next(events)["series"] == {}
            posted = httpx.post(
                f"{replica_a.url}/v1/telemetry", json=_telemetry("d-a", 1.5), headers=headers
            )
            assert posted.status_code == 204, posted.text
            posted_at = time.monotonic()
            update = next(events)
            shown_s = time.monotonic() - posted_at
        assert update["series"]["policy_ms"]["value"] == [1.5]
        assert update["drones"] == {"d-a": 1}
        assert shown_s < PROPAGATION_S, f"shown on the other replica after {shown_s:.2f} s"

        replica_a.stop()
        assert client_b.get("/v1/telemetry").json()["drones"] == {"d-a": 1}
        assert client_b.post("/v1/telemetry", json=_telemetry("d-b", 2.5)).status_code == 204
        replica_a.start()
        within(10, lambda: _shows_drones(replica_a.url, headers, {"d-a", "d-b"}))
    print(f"\ntelemetry posted to A streamed from B after {shown_s:.3f} s")


def _shows_drones(url: str, headers: dict[str, str], drones: set[str]) -> bool:
    """Whether the replica at ``url`` shows exactly ``drones``."""
    return set(httpx.get(f"{url}/v1/telemetry", headers=headers).json()["drones"]) == drones


@pytest.mark.parametrize(
    ("url", "expected"),
    [
        ("postgresql://nobody:secret@127.0.0.1:1/none", "cannot open postgresql://nobody@"),
        ("mysql://x/y", "gallery"),
    ],
)
def test_a_gallery_that_cannot_be_opened_is_one_line_and_exit_code_2(
    tmp_path: Path, url: str, expected: str
) -> None:
    done = subprocess.run(
        python_argv("-m", "activeface", "server", "--data-dir", str(tmp_path),
                    "--gallery", url, "--port", "0"),
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], done.stderr
    assert "secret" not in done.stderr
    assert "Traceback" not in done.stderr


def test_bench_load_on_two_replicas_loses_nothing(postgres_url: str) -> None:
    """``bench load`` against 2 replicas of one PostgreSQL gallery, briefly: no errors, and every
    acknowledged enrolment is on both replicas' listings."""
    done = subprocess.run(
        python_argv("-m", "activeface", "bench", "load", "--replicas", "2",
                    "--shared-gallery", postgres_url, "--clients", "4", "--seconds", "4",
                    "--no-progress", "--json", "--detector", "hog"),
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(done.stdout)
    assert report["replicas"] == 2 and report["gallery"] == "postgresql"
    assert report["errors"] == 0, report["error_samples"]
    assert report["acknowledged_enrolments"] > 0 and report["lost_enrolments"] == 0
    assert report["operations"]["identify"]["count"] > 0


def test_bench_load_refuses_replicas_without_a_shared_gallery() -> None:
    done = subprocess.run(
        python_argv("-m", "activeface", "bench", "load", "--replicas", "2"),
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1 and "--shared-gallery" in done.stderr
