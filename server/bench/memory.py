"""``activeface bench memory``: the server's resident memory under 12 MP uploads.

The server runs as its own process on loopback; its RSS is sampled from ``/proc`` every 10 ms
while clients send 4000x3000 JPEGs with one face: first one at a time, then all at once. The
figures are what an operator sizes a machine by: peak RSS above idle while the concurrent
requests run, and RSS after the burst settles (memory a server keeps is memory a second burst
cannot use).
"""

from __future__ import annotations

import statistics
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx

from activeface.machine import describe_machine, process_memory_mb
from activeface.process import ServerProcess
from activeface.samples import load_photo, to_jpeg
from activeface.server.bench.options import MemoryBenchOptions
from activeface.server.bench.server import BENCH_KEY

IMAGE_SIZE = (4000, 3000)
FACE_PHOTO_HEIGHT_PX = 1500
"""The portrait is pasted this tall (its face ~600 px), as in a 12 MP photo taken at a few m."""


def large_image() -> bytes:
    """A 4000x3000 JPEG (q90) holding one real face on a smooth background."""
    from PIL import Image

    photo = load_photo("grace_hopper")
    scale = FACE_PHOTO_HEIGHT_PX / photo.height
    portrait = photo.resize((round(photo.width * scale), FACE_PHOTO_HEIGHT_PX))
    # A left-to-right gradient: a real background has structure, yet the JPEG stays ~1 MB.
    gradient = Image.linear_gradient("L").resize(IMAGE_SIZE).convert("RGB")
    gradient.paste(portrait, ((IMAGE_SIZE[0] - portrait.width) // 2, 600))
    return to_jpeg(gradient)


def _rss_mb(pid: int) -> float:
    rss = process_memory_mb("VmRSS", pid)
    if rss is None:
        raise RuntimeError(f"no VmRSS for process {pid}: bench memory needs Linux's /proc")
    return rss


class _RssSampler:
    """The peak of a process's RSS over a ``with`` block, sampled every ``interval_s``."""

    def __init__(self, pid: int, interval_s: float = 0.01) -> None:
        self.pid = pid
        self.interval_s = interval_s
        self.peak_mb = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak_mb = max(self.peak_mb, _rss_mb(self.pid))
            self._stop.wait(self.interval_s)

    def __enter__(self) -> _RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak_mb = max(self.peak_mb, _rss_mb(self.pid))


def _identify(url: str, image: bytes) -> tuple[int, float, bool]:
    """(status, latency ms, whether a 503 carried Retry-After) of one request."""
    start = time.perf_counter()
    response = httpx.post(
        f"{url}/v1/identify",
        content=image,
        headers={"Content-Type": "image/jpeg", "X-API-Key": BENCH_KEY},
        timeout=300.0,
    )
    latency_ms = (time.perf_counter() - start) * 1000.0
    if response.status_code == 200 and len(response.json()["faces"]) != 1:
        raise RuntimeError("the benchmark image should hold exactly one face")
    return response.status_code, latency_ms, "retry-after" in response.headers


def run_memory_benchmark(options: MemoryBenchOptions) -> dict[str, object]:
    image = large_image()
    with (
        tempfile.TemporaryDirectory(prefix="activeface-bench-") as data_dir,
        ServerProcess(
            Path(data_dir), extra_args=options.server_args, env={"ACTIVEFACE_API_KEY": BENCH_KEY}
        ) as server,
    ):
        ready = httpx.get(f"{server.url}/readyz").json()
        idle_mb = _rss_mb(server.pid)
        with _RssSampler(server.pid) as sequential_rss:
            sequential = [_identify(server.url, image) for _ in range(options.sequential)]
        after_sequential_mb = _rss_mb(server.pid)
        with (
            _RssSampler(server.pid) as concurrent_rss,
            ThreadPoolExecutor(options.concurrent) as pool,
        ):
            burst = list(
                pool.map(lambda _: _identify(server.url, image), range(options.concurrent))
            )
        time.sleep(options.settle_s)
        settled_mb = _rss_mb(server.pid)
    statuses = [status for status, _, _ in sequential + burst]
    refused_without_retry_after = sum(
        1 for status, _, retry_after in burst if status == 503 and not retry_after
    )
    return {
        "image": f"{IMAGE_SIZE[0]}x{IMAGE_SIZE[1]} JPEG, {len(image)} bytes, one face",
        "idle_rss_mb": round(idle_mb, 1),
        "sequential": {
            "requests": options.sequential,
            "p50_ms": round(statistics.median(ms for _, ms, _ in sequential), 1),
            "peak_rss_mb": round(sequential_rss.peak_mb - idle_mb, 1),
            "rss_after_mb": round(after_sequential_mb - idle_mb, 1),
        },
        "concurrent": {
            "requests": options.concurrent,
            "ok": sum(1 for status, _, _ in burst if status == 200),
            "refused_503": sum(1 for status, _, _ in burst if status == 503),
            "peak_rss_mb": round(concurrent_rss.peak_mb - idle_mb, 1),
            "max_ms": round(max(ms for _, ms, _ in burst), 1),
        },
        "settled_rss_mb": round(settled_mb - idle_mb, 1),
        "settle_s": options.settle_s,
        "all_answered": all(status in (200, 503) for status in statuses)
        and refused_without_retry_after == 0,
        "statuses": sorted(set(statuses)),
        "backend": ready["backend"],
        "detector": ready["detector"],
        "server_args": list(options.server_args),
        "machine": describe_machine(),
    }
