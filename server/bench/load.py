"""``activeface bench load``: many clients at once, identify and gallery reads during enrolments.

Each client is a thread with its own HTTP connection. ``writers`` of them enrol new identities
(one real sample photo each) as fast as the server answers; the others cycle through identify
(a 640x480 JPEG with one real face), list the gallery's first page and look one identity up.
Every request counts once, with its latency, as ok or as an error (a transport failure or an
unexpected status). After the run every replica's listing is checked against every
acknowledged enrolment, and the identities this run created are deleted again.

By default the server is started here as its own process on loopback (a temporary gallery);
``replicas`` starts several on one ``shared_gallery`` (PostgreSQL), client i talking to replica
i mod n; ``url`` points the clients at a running server (or load balancer) instead (its gallery
key is then needed).
"""

from __future__ import annotations

import secrets
import statistics
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from functools import partial
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, TextColumn, TimeRemainingColumn

from activeface.machine import describe_machine
from activeface.process import ServerProcess
from activeface.reporting import Progress
from activeface.samples import load_photo, to_jpeg, variant
from activeface.server.bench.options import LoadBenchOptions
from activeface.server.bench.server import benchmark_image

OPERATIONS = ("identify", "list_identities", "get_identity", "enroll")
READER_CYCLE = ("identify", "list_identities", "get_identity")
REQUEST_TIMEOUT_S = 300.0
"""Generous: with 16 clients on 2 cores one identify waits for the 15 others."""

MAX_ERROR_SAMPLES = 5


@dataclass
class _Tally:
    latencies_ms: list[float] = field(default_factory=list)
    errors: int = 0


class _Recorder:
    """Latencies and errors per operation, and the enrolments the server acknowledged."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.tallies = {name: _Tally() for name in OPERATIONS}
        self.error_samples: list[str] = []
        self.acknowledged: list[str] = []
        """Ids of identities whose enrolment was answered 201."""

    def record(self, operation: str, latency_ms: float, error: str | None) -> None:
        with self._lock:
            tally = self.tallies[operation]
            if error is None:
                tally.latencies_ms.append(latency_ms)
                return
            tally.errors += 1
            if len(self.error_samples) < MAX_ERROR_SAMPLES:
                self.error_samples.append(f"{operation}: {error}")

    def acknowledge(self, identity_id: str) -> None:
        with self._lock:
            self.acknowledged.append(identity_id)

    def completed(self) -> int:
        with self._lock:
            return sum(len(t.latencies_ms) + t.errors for t in self.tallies.values())


@dataclass(frozen=True)
class _Workload:
    query_jpeg: bytes
    enrol_jpegs: tuple[bytes, ...]
    seed_identity_id: str
    run_tag: str


def _unexpected(response: httpx.Response) -> str:
    return f"HTTP {response.status_code}: {response.text[:200]}"


def _timed(
    recorder: _Recorder, operation: str, call: Callable[[], httpx.Response], expected: int
) -> httpx.Response | None:
    """Send one request; record its latency or its error. The response when it was expected."""
    start = time.perf_counter()
    try:
        response = call()
    except httpx.HTTPError as error:
        recorder.record(operation, 0.0, f"{type(error).__name__}: {error}")
        return None
    latency_ms = (time.perf_counter() - start) * 1000.0
    if response.status_code != expected:
        recorder.record(operation, latency_ms, _unexpected(response))
        return None
    recorder.record(operation, latency_ms, None)
    return response


def _reader(
    client: httpx.Client, work: _Workload, recorder: _Recorder, deadline: float, index: int
) -> None:
    step = index  # readers start at different points of the cycle
    while time.monotonic() < deadline:
        operation = READER_CYCLE[step % len(READER_CYCLE)]
        step += 1
        if operation == "identify":
            identify = partial(
                client.post,
                "/v1/identify",
                content=work.query_jpeg,
                headers={"Content-Type": "image/jpeg"},
            )
            response = _timed(recorder, operation, identify, 200)
            if response is not None and not response.json()["faces"]:
                recorder.record(operation, 0.0, "no face found in the benchmark image")
        elif operation == "list_identities":
            first_page = partial(client.get, "/v1/identities", params={"limit": 100})
            _timed(recorder, operation, first_page, 200)
        else:
            lookup = partial(client.get, f"/v1/identities/{work.seed_identity_id}")
            _timed(recorder, operation, lookup, 200)


def _writer(
    client: httpx.Client, work: _Workload, recorder: _Recorder, deadline: float, index: int
) -> None:
    number = 0
    while time.monotonic() < deadline:
        image = work.enrol_jpegs[(index + number) % len(work.enrol_jpegs)]
        name = f"{work.run_tag}-w{index}-{number}"
        number += 1
        enrol = partial(
            client.post,
            "/v1/identities",
            data={"name": name},
            files=[("images", (f"{name}.jpg", image, "image/jpeg"))],
        )
        response = _timed(recorder, "enroll", enrol, 201)
        if response is not None:
            recorder.acknowledge(str(response.json()["id"]))


def _summary(recorder: _Recorder, elapsed_s: float) -> dict[str, dict[str, float | int]]:
    report: dict[str, dict[str, float | int]] = {}
    for operation, tally in recorder.tallies.items():
        latencies = tally.latencies_ms
        report[operation] = {
            "count": len(latencies) + tally.errors,
            "errors": tally.errors,
            "p50_ms": round(statistics.median(latencies), 1) if latencies else 0.0,
            "p99_ms": round(float(np.percentile(latencies, 99)), 1) if latencies else 0.0,
            "max_ms": round(max(latencies), 1) if latencies else 0.0,
            "rps": round(len(latencies) / elapsed_s, 2),
        }
    return report


@contextmanager
def _server_urls(options: LoadBenchOptions) -> Iterator[tuple[list[str], str]]:
    """(base URLs, gallery key): the server at ``options.url``, or ``options.replicas``
    started here on one gallery."""
    if options.url is not None:
        if options.api_key is None:
            raise ValueError("a server given by --url needs its gallery key (ACTIVEFACE_API_KEY)")
        yield [options.url.rstrip("/")], options.api_key.get_secret_value()
        return
    key = secrets.token_urlsafe(24)
    env = {"ACTIVEFACE_API_KEY": key}
    if options.shared_gallery:  # in the environment: a command line is every user's to read
        env["ACTIVEFACE_GALLERY"] = options.shared_gallery
    with tempfile.TemporaryDirectory(prefix="activeface-load-") as data_dir, ExitStack() as stack:
        servers = [
            stack.enter_context(
                ServerProcess(
                    Path(data_dir) / f"replica-{number}",
                    extra_args=list(options.server_args),
                    env=env,
                )
            )
            for number in range(options.replicas)
        ]
        yield [server.url for server in servers], key


def _run_clients(
    urls: list[str], key: str, work: _Workload, options: LoadBenchOptions, recorder: _Recorder
) -> float:
    """Run every client until the deadline (client i talks to ``urls[i % len(urls)]``); the
    seconds from start until the last one ended."""
    writers = min(options.writer_count, options.clients)
    threads: list[threading.Thread] = []
    with ExitStack() as stack:
        start = time.monotonic()
        deadline = start + options.seconds
        for index in range(options.clients):
            client = stack.enter_context(
                httpx.Client(
                    base_url=urls[index % len(urls)],
                    timeout=REQUEST_TIMEOUT_S,
                    headers={"X-API-Key": key},
                )
            )
            if index < writers:
                target, args = _writer, (client, work, recorder, deadline, index)
            else:
                target, args = _reader, (client, work, recorder, deadline, index)
            thread = threading.Thread(target=target, args=args, name=f"load-{index}")
            thread.start()
            threads.append(thread)
        _show_progress(threads, recorder, start, options)
        for thread in threads:
            thread.join()
        return time.monotonic() - start


def _show_progress(
    threads: list[threading.Thread], recorder: _Recorder, start: float, options: LoadBenchOptions
) -> None:
    """A progress bar on stderr (stdout keeps only the report) until every client is done."""
    with Progress(
        TextColumn("load"),
        BarColumn(),
        TextColumn("{task.fields[done]} requests"),
        TimeRemainingColumn(),
        console=Console(stderr=True),
        transient=True,
        disable=not options.progress,
    ) as progress:
        task = progress.add_task("load", total=options.seconds, done=0)
        while any(thread.is_alive() for thread in threads):
            elapsed = min(time.monotonic() - start, options.seconds)
            progress.update(task, completed=elapsed, done=recorder.completed())
            time.sleep(0.25)


def _every_identity(client: httpx.Client) -> list[dict[str, Any]]:
    """The whole listing, page by page."""
    identities: list[dict[str, Any]] = []
    params: dict[str, str | int] = {"limit": 1000}
    while True:
        page = client.get("/v1/identities", params=params).json()
        identities += page["identities"]
        if page["next_cursor"] is None:
            return identities
        params["cursor"] = page["next_cursor"]


def _check_and_clean_gallery(
    clients: list[httpx.Client], recorder: _Recorder, work: _Workload
) -> dict[str, int]:
    """Acknowledged enrolments missing from any replica's listing (an identity missing from two
    counts twice), then delete (through the first) what this run created."""
    lost = 0
    for replica in clients:
        listed = {item["id"]: item for item in _every_identity(replica)}
        lost += sum(
            1
            for identity_id in recorder.acknowledged
            if identity_id not in listed or listed[identity_id]["num_images"] != 1
        )
    client = clients[0]
    created = [item["id"] for item in listed.values() if str(item["name"]).startswith(work.run_tag)]
    for identity_id in created:
        client.delete(f"/v1/identities/{identity_id}")
    return {
        "acknowledged_enrolments": len(recorder.acknowledged),
        "lost_enrolments": lost,
        "deleted_after_run": len(created),
    }


def run_load_benchmark(options: LoadBenchOptions) -> dict[str, object]:
    if options.clients < 2:
        raise ValueError("the load benchmark needs at least 2 clients (a writer and a reader)")
    hopper, collins = load_photo("grace_hopper"), load_photo("eileen_collins")
    enrol_jpegs = tuple(to_jpeg(image) for image in (hopper, collins, variant(hopper)))
    run_tag = f"load-{secrets.token_hex(4)}"
    recorder = _Recorder()
    started_at = datetime.now(timezone.utc)
    with _server_urls(options) as (urls, key), ExitStack() as stack:
        clients = [
            stack.enter_context(
                httpx.Client(base_url=url, timeout=REQUEST_TIMEOUT_S, headers={"X-API-Key": key})
            )
            for url in urls
        ]
        client = clients[0]
        ready = client.get("/readyz").raise_for_status().json()
        seed = client.post(
            "/v1/identities",
            data={"name": f"{run_tag}-seed"},
            files=[("images", ("seed.jpg", enrol_jpegs[0], "image/jpeg"))],
        ).raise_for_status()
        work = _Workload(benchmark_image(), enrol_jpegs, str(seed.json()["id"]), run_tag)
        # Warm-up outside the measurement: the first identify builds the detector's graph.
        client.post(
            "/v1/identify", content=work.query_jpeg, headers={"Content-Type": "image/jpeg"}
        ).raise_for_status()
        elapsed_s = _run_clients(urls, key, work, options, recorder)
        gallery = _check_and_clean_gallery(clients, recorder, work)
    operations = _summary(recorder, elapsed_s)
    return {
        "operations": operations,
        "errors": sum(int(op["errors"]) for op in operations.values()),
        **gallery,
        "error_samples": recorder.error_samples,
        "clients": options.clients,
        "writers": min(options.writer_count, options.clients),
        "seconds": round(elapsed_s, 1),
        "server": "external" if options.url else "started here",
        "replicas": len(urls),
        "gallery": "external"
        if options.url
        else "postgresql"
        if options.shared_gallery
        else "sqlite",
        "backend": ready["backend"],
        "detector": ready["detector"],
        "server_args": list(options.server_args),
        "date": started_at.isoformat(timespec="seconds"),
        "machine": describe_machine(),
    }
