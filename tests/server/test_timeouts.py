"""The server's timeouts that test_http_limits.py does not wait out: ``--queue-timeout-s`` (a
request waiting for the pixel budget), ``--keep-alive-timeout-s`` (an idle connection) and
``--shutdown-timeout-s`` (requests still running at SIGTERM), each on a real server process,
waited for, with what follows checked."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest

from activeface.process import ServerProcess
from activeface.samples import framed, load_photo, to_jpeg

pytestmark = pytest.mark.integration

QUEUE_TIMEOUT_S = 0.1
KEEP_ALIVE_TIMEOUT_S = 1
SHUTDOWN_TIMEOUT_S = 1


@pytest.fixture(scope="module")
def image() -> bytes:
    """~2 MP with one face: HOG takes a few tenths of a second on it, far above 0.1 s."""
    return to_jpeg(framed(load_photo("grace_hopper"), 1600, 1200))


def _serial_server(data_dir: Path, api_key: str, **env: str) -> ServerProcess:
    """A server that runs one image at a time (the budget is one pixel) and lets 16 wait."""
    return ServerProcess(
        data_dir,
        extra_args=["--detector", "hog"],
        env={"ACTIVEFACE_API_KEY": api_key, "ACTIVEFACE_MAX_INFLIGHT_PIXELS": "1",
             "ACTIVEFACE_MAX_QUEUED_IMAGES": "16", **env},
    )  # fmt: skip


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, api_key: str) -> Iterator[ServerProcess]:
    with _serial_server(
        tmp_path_factory.mktemp("timeouts"), api_key,
        ACTIVEFACE_QUEUE_TIMEOUT_S=str(QUEUE_TIMEOUT_S),
        ACTIVEFACE_KEEP_ALIVE_TIMEOUT_S=str(KEEP_ALIVE_TIMEOUT_S),
    ) as running:  # fmt: skip
        yield running


def _identify(server: ServerProcess, api_key: str, image: bytes) -> tuple[int, float, str]:
    """(status or 0 when the connection ended without an answer, seconds, error code)."""
    started = time.monotonic()
    try:
        response = httpx.post(
            f"{server.url}/v1/identify", content=image,
            headers={"Content-Type": "image/jpeg", "X-API-Key": api_key}, timeout=60,
        )  # fmt: skip
    except httpx.TransportError:
        return 0, time.monotonic() - started, ""
    code = "" if response.status_code == 200 else response.json()["error"]["code"]
    if response.status_code == 503:
        assert int(response.headers["retry-after"]) >= 1
    return response.status_code, time.monotonic() - started, code


def _waiting(server: ServerProcess, api_key: str) -> float:
    """The server's ``activeface_images_waiting``: requests queued for the pixel budget."""
    text = httpx.get(f"{server.url}/metrics", headers={"X-API-Key": api_key}, timeout=10).text
    (line,) = [line for line in text.splitlines() if line.startswith("activeface_images_waiting ")]
    return float(line.split()[1])


def test_a_request_waiting_past_queue_timeout_gets_503_overloaded(
    server: ServerProcess, api_key: str, image: bytes
) -> None:
    with ThreadPoolExecutor(4) as pool:
        answers = list(pool.map(lambda _: _identify(server, api_key, image), range(4)))
    done = [a for a in answers if a[0] == 200]
    waited = [a for a in answers if a[0] == 503]
    assert done and waited, answers
    assert {code for _, _, code in waited} == {"overloaded"}
    slowest_done = max(seconds for _, seconds, _ in done)
    for _, seconds, _ in waited:  # gave up after the queue timeout, not after the work
        assert QUEUE_TIMEOUT_S * 0.9 <= seconds < slowest_done, answers


def test_an_idle_keep_alive_connection_is_closed_after_keep_alive_timeout(
    server: ServerProcess,
) -> None:
    with socket.create_connection((server.host, server.port), timeout=30) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        data = b""
        while b"\r\n\r\n" not in data:
            data += sock.recv(65536)
        head, _, body = data.partition(b"\r\n\r\n")
        assert head.startswith(b"HTTP/1.1 200")
        length = int(next(line.split(b":")[1] for line in head.split(b"\r\n")
                          if line.lower().startswith(b"content-length")))  # fmt: skip
        while len(body) < length:
            body += sock.recv(65536)
        answered = time.monotonic()
        assert sock.recv(65536) == b""  # the server closes the idle connection
        idle_s = time.monotonic() - answered
    assert KEEP_ALIVE_TIMEOUT_S * 0.9 <= idle_s < KEEP_ALIVE_TIMEOUT_S + 2, idle_s


def test_sigterm_cancels_requests_still_running_after_shutdown_timeout(
    tmp_path: Path, api_key: str, image: bytes
) -> None:
    """16 images queued behind each other (seconds of work); SIGTERM once they wait: the
    server ends what is left after ``shutdown_timeout_s``, not after the work."""
    server = _serial_server(
        tmp_path / "data", api_key, ACTIVEFACE_SHUTDOWN_TIMEOUT_S=str(SHUTDOWN_TIMEOUT_S),
        ACTIVEFACE_QUEUE_TIMEOUT_S="120",
    )  # fmt: skip
    answers: list[tuple[int, float, str]] = []
    with server:
        clients = [
            threading.Thread(target=lambda: answers.append(_identify(server, api_key, image)))
            for _ in range(16)
        ]
        for client in clients:
            client.start()
        # SIGTERM once most of them wait for the budget: work in progress, not uploads.
        deadline = time.monotonic() + 60
        while _waiting(server, api_key) < 8:
            assert time.monotonic() < deadline, "the requests did not queue"
            time.sleep(0.05)
        started = time.monotonic()
        server.stop(grace_s=60)
        exited_s = time.monotonic() - started
        for client in clients:
            client.join(timeout=60)
    assert server.returncode in (0, -15), server.returncode  # exited by itself, not killed
    unanswered = [a for a in answers if a[0] != 200]
    assert len(answers) == 16 and unanswered, answers  # cancelled: the work was not finished
    answered_s = sorted(seconds for status, seconds, _ in answers if status == 200)
    print(f"exited {exited_s:.2f} s after SIGTERM; {len(answered_s)} of 16 answered")
    assert SHUTDOWN_TIMEOUT_S * 0.9 <= exited_s < SHUTDOWN_TIMEOUT_S + 5, exited_s
