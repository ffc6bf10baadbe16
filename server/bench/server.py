"""``activeface bench server``: /v1/identify latency (sequential) and throughput (concurrent).

The server runs as its own process on loopback, as users run it; the clients are threads here.
The image is a JPEG (640x480 unless ``--size``) holding one real face (a shipped public-domain
photo).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np

from activeface.machine import describe_machine
from activeface.process import ServerProcess
from activeface.reporting import progress_console, track
from activeface.samples import framed, load_photo, to_jpeg
from activeface.server.bench.options import ServerBenchOptions

IMAGE_SIZE = (640, 480)
BENCH_KEY = "bench"
"""The admin key of the servers the benchmarks start (each on a throw-away data dir)."""
_AUTH = {"X-API-Key": BENCH_KEY}


def benchmark_image(size: tuple[int, int] = IMAGE_SIZE) -> bytes:
    """The JPEG of ``size`` (width, height px) with one face used by the server benchmarks."""
    return to_jpeg(framed(load_photo("grace_hopper"), *size))


def _identify(client: httpx.Client, image: bytes) -> float:
    start = time.perf_counter()
    response = client.post("/v1/identify", content=image, headers={"Content-Type": "image/jpeg"})
    elapsed_ms = (time.perf_counter() - start) * 1000.0
    response.raise_for_status()
    if len(response.json()["faces"]) != 1:
        raise RuntimeError("the benchmark image should hold exactly one face")
    return elapsed_ms


def run_server_benchmark(options: ServerBenchOptions) -> dict[str, object]:
    image = benchmark_image(options.size)
    with (
        tempfile.TemporaryDirectory(prefix="activeface-bench-") as data_dir,
        ServerProcess(
            Path(data_dir), extra_args=options.server_args, env={"ACTIVEFACE_API_KEY": BENCH_KEY}
        ) as server,
        httpx.Client(base_url=server.url, timeout=120.0, headers=_AUTH) as client,
    ):
        ready = client.get("/readyz").json()
        _identify(client, image)  # warm-up: first-call allocations
        latencies = [
            _identify(client, image)
            for _ in track(
                range(options.requests),
                description="sequential",
                transient=True,
                console=progress_console(),
            )
        ]
        clients = [
            httpx.Client(base_url=server.url, timeout=120.0, headers=_AUTH)
            for _ in range(options.concurrency)
        ]
        try:
            start = time.perf_counter()
            with ThreadPoolExecutor(options.concurrency) as pool:
                list(
                    pool.map(
                        lambda i: _identify(clients[i % options.concurrency], image),
                        range(options.concurrent_requests),
                    )
                )
            rps = options.concurrent_requests / (time.perf_counter() - start)
        finally:
            for extra in clients:
                extra.close()
    return {
        "p50_ms": round(statistics.median(latencies), 2),
        "p99_ms": round(float(np.percentile(latencies, 99)), 2),
        "rps": round(rps, 2),
        "concurrency": options.concurrency,
        "image": f"{options.size[0]}x{options.size[1]}",
        "backend": ready["backend"],
        "detector": ready["detector"],
        "server_args": list(options.server_args),
        "requests": options.requests,
        "machine": describe_machine(),
    }
